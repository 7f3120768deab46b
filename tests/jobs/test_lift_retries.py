"""The shard's lift retries: a lift that is clear but moves a joint faster than the
WAM's limits is lifted again, and the retry that keeps clear and within the limits
wins (``shard._lift_score``, ``shard._lift_all``)."""

import math

import pytest
import torch

from torchpromp.jobs import shard
from torchpromp.jobs.generate import DEFAULT_RECIPE
from torchpromp.jobs.model import build_model
from torchpromp.jobs.recipe import load_recipe
from torchpromp.robots.lift import SwivelLift
from torchpromp.robots.wam import WAM7_ACCELERATION_LIMITS, WAM7_VELOCITY_LIMITS

F64 = torch.float64
T = 41


@pytest.fixture(scope="module")
def model():
    return build_model(load_recipe(DEFAULT_RECIPE))


def _fake_lift(n: int, margin: float, speed_ratio: float) -> SwivelLift:
    """``n`` lifts with a constant whole-arm margin whose joint 3 moves as a sine at
    ``speed_ratio`` of its speed limit (its acceleration then follows from the fps)."""
    t = torch.arange(T, dtype=F64) / 20
    qd = torch.zeros(n, T, 7, dtype=F64)
    qd[..., 2] = speed_ratio * WAM7_VELOCITY_LIMITS[2] * torch.sin(math.pi * t / t[-1])
    q = qd.cumsum(1) / 20
    return SwivelLift(q, qd, torch.zeros(n, T, dtype=F64), torch.zeros(n, T, dtype=F64),
                      torch.full((n, T), margin, dtype=F64),
                      torch.ones(n, T, dtype=torch.bool), torch.ones(n, dtype=torch.bool))


def test_score_ranks_clear_and_slow_first_then_by_shortfall(model):
    clear_slow = shard._lift_score(model, _fake_lift(1, 0.02, 0.5))
    clear_fast = shard._lift_score(model, _fake_lift(1, 0.02, 1.1))
    faster = shard._lift_score(model, _fake_lift(1, 0.02, 1.3))
    short_slow = shard._lift_score(model, _fake_lift(1, -0.004, 0.5))
    short_fast = shard._lift_score(model, _fake_lift(1, -0.004, 1.1))
    assert float(clear_slow) == pytest.approx(0.02)  # the margin itself
    # 10 % over the speed limit ranks as RATE_SCORE / 10 into a clearance
    over = 1.1 * WAM7_VELOCITY_LIMITS[2]
    assert float(clear_fast) == pytest.approx(-shard.RATE_SCORE * (over / WAM7_VELOCITY_LIMITS[2]
                                                                    - 1), rel=1e-6)
    assert float(clear_slow) > 0 > float(clear_fast) > float(faster)
    assert float(short_slow) == pytest.approx(-0.004)
    assert float(short_fast) < float(short_slow)
    # the acceleration counts too: the same speed profile squeezed into fewer frames
    lifted = _fake_lift(1, 0.02, 0.9)
    lifted.qd[0, 10:20, 2] = lifted.qd[0, 20, 2]  # a step in speed: a large acceleration
    qdd = torch.gradient(lifted.qd, spacing=1 / 20, dim=1, edge_order=2)[0]
    assert float((qdd[..., 2].abs() / WAM7_ACCELERATION_LIMITS[2]).max()) > 1
    assert float(shard._lift_score(model, lifted)) < 0


def test_lift_all_keeps_the_retry_within_the_limits(model, monkeypatch):
    """The first lift of path 1 is clear but too fast; of the retries (one batched call,
    each row with its variant's options), only the one at half the swivel rate keeps
    the limits: that one is kept, with its branch; path 0 (clear and slow the first
    time) is not lifted again."""
    calls = []

    def fake(model_, xy, xy_dot, obs3, radii, branch, buffer=shard.LIFT_BUFFER,
             max_rate=shard.LIFT_MAX_RATE, raise_elbow=0.0):
        n = xy.shape[0]
        calls.append(n)
        if len(calls) == 1:  # the first lift: path 0 fine, path 1 too fast
            lifted = _fake_lift(n, 0.02, 0.5)
            fast = _fake_lift(n, 0.03, 1.2)
            lifted.qd[1], lifted.q[1], lifted.margin[1] = fast.qd[1], fast.q[1], fast.margin[1]
            return lifted
        # the retries: one row per variant, each row's options as the variant says
        want = [(1 if v.get("other_side") else 0, v.get("buffer", shard.LIFT_BUFFER),
                 v.get("max_rate", shard.LIFT_MAX_RATE), v.get("raise_elbow", 0.0))
                for v in shard.RETRIES]
        got = list(zip(branch.tolist(), buffer.tolist(), max_rate.tolist(),
                       raise_elbow.tolist(), strict=True))
        assert got == want
        good, bad = _fake_lift(n, 0.01, 0.8), _fake_lift(n, 0.05, 1.05)
        for i, (b, buf, rate, up) in enumerate(got):
            if not (rate == 0.5 and buf == shard.LIFT_BUFFER and b == 0 and up == 0.0):
                good.qd[i], good.q[i], good.margin[i] = bad.qd[i], bad.q[i], bad.margin[i]
        return good

    monkeypatch.setattr(shard, "_lift", fake)
    monkeypatch.setattr(shard, "_preferred_branch",
                        lambda m, xy, o, r: torch.zeros(xy.shape[0], dtype=torch.long))
    xy = torch.zeros(2, T, 2, dtype=F64)
    out = shard._lift_all(model, xy, xy, torch.zeros(2, 2, 3, dtype=F64),
                          torch.full((2, 2), 0.03, dtype=F64), torch.ones(2, dtype=torch.bool))
    assert calls == [2, len(shard.RETRIES)]  # only path 1 is lifted again, every variant
    assert float(out["margin"][0]) == pytest.approx(0.02)
    assert float(out["margin"][1]) == pytest.approx(0.01)  # the half-rate retry's
    assert float(out["score"][1]) == pytest.approx(0.01)
    speed = (out["qd"][1].abs() / torch.tensor(WAM7_VELOCITY_LIMITS, dtype=F64)).max()
    assert float(speed) <= 1
    assert out["branch"].tolist() == [0, 0]
