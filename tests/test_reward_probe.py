"""The reward probe's still-state table for cartpole (the episode rating is tested on a real
export in test_export.py)."""

import numpy as np

from zenpref.runtime.artefacts.reward_probe import CARTPOLE_STATES, cartpole_states


def test_the_cartpole_table_rates_each_still_state_and_the_margin_of_the_better_rail_end():
    seen: list[np.ndarray] = []

    def reward(obs: np.ndarray, action: np.ndarray) -> np.ndarray:
        seen.append(action)
        return obs[:, 0] * 0.1 + obs[:, 1]  # cart position a little, uprightness a lot

    table = cartpole_states(reward)
    assert table["upright_centre"] == 1.0 and table["down_centre"] == -1.0
    assert table["down_left_edge"] == -1.18 and table["down_right_edge"] == -0.82
    assert table["edge_over_upright"] == -1.82  # this reward prefers balancing
    assert seen[0].shape == (len(CARTPOLE_STATES), 1) and not seen[0].any()  # action 0

    parked = cartpole_states(lambda obs, _a: np.abs(obs[:, 0]) - 0.5 * obs[:, 1])
    assert parked["edge_over_upright"] == round(1.8 + 0.5 - (-0.5), 3)  # 2.8 > 0: it prefers parking
