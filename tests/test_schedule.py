from zenpref.reward_service.schedule import FeedbackSchedule


def test_rounds_come_every_num_interact_truncated_to_the_budget_and_none_at_the_last_step():
    schedule = FeedbackSchedule(first_at=1000, every=1000, per_round=30, budget=100, end=4000)
    asked = {}
    for step in range(0, 4001, 25):
        if count := schedule.due(step):
            asked[step] = count
            schedule.round_done(count)
    # 1000, 2000, 3000 full; the round due at 4000, the run's last step, is not asked (it
    # would spend 10 labels on a reward no policy is trained with).
    assert asked == {1000: 30, 2000: 30, 3000: 30}
    schedule.end = None
    assert schedule.due(4000) == 10, "without an end the last round is truncated to the budget"
