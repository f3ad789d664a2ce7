"""Actuation models: the due time of a command under each model, and their CLI spelling."""

from __future__ import annotations

import numpy as np
import pytest

from flexarm_plant.actuation import (
    ActuationModel,
    FixedDelay,
    OnArrival,
    RandomDelay,
    Replayed,
    ZeroOrderHold,
    parse_actuation,
)


def test_each_model_gives_its_due_time():
    assert ZeroOrderHold().due(0.25, 0.9, 3) == 0.25
    assert FixedDelay(0.012).due(0.25, 0.9, 3) == 0.25 + 0.012
    assert OnArrival().due(0.25, 0.2625, 3) == 0.2625
    assert Replayed({3: 0.27, 4: 0.31}).due(0.25, None, 4) == 0.31
    for model in (ZeroOrderHold(), FixedDelay(0.0), OnArrival(), Replayed({}),
                  RandomDelay([0.001])):
        assert isinstance(model, ActuationModel) and model.name


def test_models_refuse_what_they_cannot_answer():
    with pytest.raises(ValueError, match="arrival time"):
        OnArrival().due(0.1, None, 0)
    with pytest.raises(KeyError, match="command 7"):
        Replayed({1: 0.1}).due(0.0, None, 7)
    with pytest.raises(ValueError):
        FixedDelay(-0.001)
    with pytest.raises(ValueError):
        FixedDelay(float("nan"))
    with pytest.raises(ValueError):
        ZeroOrderHold().due(float("inf"), None, 0)
    with pytest.raises(ValueError):
        RandomDelay([])
    with pytest.raises(ValueError):
        RandomDelay([0.001, -0.002])


def test_random_delay_is_reproducible_from_its_seed_and_draws_from_the_pool():
    pool = [0.001, 0.002, 0.005]
    a = RandomDelay(pool, seed=4)
    b = RandomDelay(pool, seed=4)
    first = [a.due(k * 0.004, None, k) - k * 0.004 for k in range(200)]
    second = [b.due(k * 0.004, None, k) - k * 0.004 for k in range(200)]
    assert first == second
    assert set(np.round(first, 12)) == set(pool)  # every pool value, nothing else
    a.reset()
    assert [a.due(k * 0.004, None, k) - k * 0.004 for k in range(200)] == first
    jitter = RandomDelay(lambda rng: 0.002 + 0.001 * rng.random(), seed=1)
    delays = [jitter.due(0.0, None, k) for k in range(100)]
    assert all(0.002 <= d < 0.003 for d in delays) and len(set(delays)) == 100
    bad = RandomDelay(lambda rng: -1.0)
    with pytest.raises(ValueError, match="invalid delay"):
        bad.due(0.0, None, 0)


@pytest.mark.parametrize(("text", "kind", "delay"), [
    ("zoh", ZeroOrderHold, None), ("on-arrival", OnArrival, None),
    ("delay:0.004", FixedDelay, 0.004), (" Delay:0 ", FixedDelay, 0.0)])
def test_parse_actuation(text, kind, delay):
    model = parse_actuation(text)
    assert type(model) is kind
    if delay is not None:
        assert model.delay == delay


@pytest.mark.parametrize("text", ["", "delay:", "delay:abc", "delay:-1", "fixed", "zoh2"])
def test_parse_actuation_refuses_nonsense(text):
    with pytest.raises(ValueError, match="actuation|delay"):
        parse_actuation(text)
