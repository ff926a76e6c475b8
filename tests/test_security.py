"""The secure profile on loopback: strangers get nothing in or out; an actor only its part."""

import time

import pytest
import zenoh

from zenpref.common import wire
from zenpref.common.security import Secure, SecurityError, make_certs
from zenpref.common.zenoh_config import BusSettings, free_port, zenoh_config

RUN = "secure-test"


@pytest.fixture(scope="module")
def certs(tmp_path_factory):
    out = tmp_path_factory.mktemp("certs")
    make_certs(out)
    return out


@pytest.fixture
def router(certs):
    endpoint = f"tls/127.0.0.1:{free_port()}"
    session = zenoh.open(
        zenoh_config(BusSettings(mode="router", listen=(endpoint,), secure=Secure(str(certs), "router")))
    )
    yield endpoint
    session.close()


def client(endpoint: str, secure: Secure | None, raw: dict | None = None) -> zenoh.Session:
    conf = zenoh_config(BusSettings(mode="client", connect=(endpoint,), secure=secure))
    for path, value in (raw or {}).items():
        conf.insert_json5(path, value)
    return zenoh.open(conf)


def collect(session: zenoh.Session, key: str) -> list[str]:
    got: list[str] = []
    session.declare_subscriber(key, lambda s: got.append(str(s.key_expr)))
    return got


def test_keys_and_passwords_are_private_and_the_router_needs_its_dictionary(certs, tmp_path):
    for path in certs.iterdir():
        private = path.name.endswith(("-key.pem", ".password")) or path.name == "credentials.txt"
        assert (path.stat().st_mode & 0o077 == 0) == private or not private, path
    with pytest.raises(SecurityError, match="missing"):
        Secure(str(tmp_path), "actor").check()
    with pytest.raises(SecurityError, match="identity"):
        Secure(str(certs), "intruder").check()


def test_an_actor_may_publish_trajectories_and_read_policy_weights_and_nothing_else(certs, router):
    keys = wire.Keys(RUN)
    learner = client(router, Secure(str(certs), "learner"))
    actor = client(router, Secure(str(certs), "actor"))
    at_learner = collect(learner, f"{keys.root}/**")
    at_actor = collect(actor, keys.policy_weights)
    time.sleep(1.0)
    actor.put(keys.traj("actor-1"), b"chunk")
    actor.put(keys.metrics("actor"), b"metrics")
    actor.put(keys.metrics("learner"), b"forged metrics")
    for forbidden in (keys.reward_weights, keys.policy_weights, keys.flow, keys.control, keys.feedback):
        actor.put(forbidden, b"forged")
    learner.put(keys.policy_weights, b"policy")
    time.sleep(1.0)
    assert at_learner.count(keys.traj("actor-1")) == 1
    # Nothing the actor forged reached the learner (its own policy put is the one it sees).
    expected = [keys.traj("actor-1"), keys.metrics("actor"), keys.policy_weights]
    assert sorted(at_learner) == sorted(expected)
    assert at_actor.count(keys.policy_weights) >= 1
    # Weights reach a subscribed actor; the reward model does not.
    spy = collect(actor, keys.reward_weights)
    time.sleep(0.5)
    learner.put(keys.reward_weights, b"reward")
    time.sleep(0.5)
    assert spy == []
    actor.close()
    learner.close()


def test_a_peer_without_a_certificate_or_with_a_wrong_password_cannot_connect(certs, router, tmp_path):
    with pytest.raises(zenoh.ZError):
        client(router, None, {"transport/link/tls/root_ca_certificate": f'"{certs / "ca.pem"}"'})
    wrong = tmp_path / "wrong"
    wrong.mkdir()
    for path in certs.iterdir():
        (wrong / path.name).write_bytes(path.read_bytes())
    (wrong / "actor.password").write_text("guessed\n")
    with pytest.raises(zenoh.ZError):
        client(router, Secure(str(wrong), "actor"))
    other_ca = tmp_path / "other"
    make_certs(other_ca)
    with pytest.raises(zenoh.ZError):
        client(router, Secure(str(other_ca), "learner"))  # a certificate from another CA


@pytest.mark.slow
def test_a_whole_run_works_under_the_secure_profile(certs, tmp_path):
    from zenpref.common.presets import resolve
    from zenpref.runtime.launcher import launch

    cfg = resolve("smoke", "pebble", ["schedule.total_env_steps=3000"], name="secure-run")
    result = launch(cfg, tmp_path / "run", timeout_s=300, secure_dir=certs)
    assert result.endpoint.startswith("tls/")
    assert result.finished and result.labels > 0, (result.exit_codes, result.restarts)
    assert all(code == 0 for code in result.exit_codes.values()), result.exit_codes
    assert result.evals and result.env_steps >= 3000
