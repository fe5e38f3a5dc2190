"""Real-time execution: the delay bookkeeping by hand on a known sequence of chunks, and eval --realtime."""

import json

import numpy as np
import pytest
import torch

from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.normalizer import Normalizer
from bikc_lite.policies import Policy
from bikc_lite.policies.encoders import obs_spec
from bikc_lite.realtime import RealTimePolicy, delay_steps
from bikc_lite.sim import make_task
from bikc_lite.sim.demos import ensure_demos
from bikc_lite.train import train_policy


class _Numbered(torch.nn.Module):
    """A stand-in generator: the n-th chunk (n = 0, 1, ...) holds 100 n + i at index i (every joint)."""

    uses_keypose = False

    def __init__(self, spec, horizon):
        super().__init__()
        self.spec, self.horizon, self.calls = spec, horizon, 0
        self.w = torch.nn.Parameter(torch.zeros(1))

    def sample(self, obs, target_keypose=None, *, rng=None, steps=None):
        n = self.calls
        self.calls += 1
        return (100.0 * n + torch.arange(self.horizon, dtype=torch.float32))[None, :, None].expand(1, -1, 14) / 1000


def _policy():
    preset = get_preset("smoke")
    spec = obs_spec("transfer_cube", "state", preset.policy)
    ident = {"min": -np.ones(14), "max": np.ones(14)}
    norm = Normalizer({"action": ident, "qpos": ident,
                       "object_poses": {"min": -np.ones(spec.state_dim - 14), "max": np.ones(spec.state_dim - 14)}})
    return Policy("cp", "transfer_cube", "state", preset, _Numbered(spec, preset.policy.horizon), norm, action_smoothing=1)


HOLD = "hold"


def _drive(wrapper, steps):
    """Step ``wrapper`` on a fixed observation; each action as the stand-in's number, or HOLD for the start pose."""
    obs = make_task("transfer_cube").reset(5)
    q0 = np.asarray(obs["qpos"])
    out = []
    for _ in range(steps):
        a = wrapper.select_action(obs)
        out.append(HOLD if np.allclose(a, q0) else int(round(a[0] * 1000)))
    return out, wrapper


def _run(latency_ms, lead, steps):
    return _drive(RealTimePolicy(_policy(), latency_ms=latency_ms, lead=lead), steps)


def test_zero_latency_is_the_paused_schedule():
    out, rt = _run(0.0, 0, 20)  # H = 16, H_a = 8: chunks 0, 1, 2 each run their first 8 actions
    assert out == list(range(8)) + list(range(100, 108)) + [200, 201, 202, 203]
    assert rt.idle_steps == 0 and rt.delays == [0, 0, 0]


def test_a_delay_drops_the_past_and_holds_until_the_first_chunk():
    # 50 ms at 50 Hz: d = 2. Requests at 0, 8, 16; chunk n arrives at 8 n + 2 and starts at its index 2.
    out, rt = _run(50.0, 0, 20)
    by_hand = [HOLD, HOLD] + list(range(2, 10)) + list(range(102, 110)) + [202, 203]
    assert out == by_hand
    assert rt.delays == [2, 2, 2] and rt.idle_steps == 2 and rt.dropped == 6


def test_lead_requests_earlier_so_a_slow_chunk_still_overlaps():
    # d = 5 (100 ms), lead 3: requests every 8 - 3 = 5 steps, at 0, 5, 10, 15; chunk n arrives at 5 n + 5
    out, rt = _run(100.0, 3, 20)
    by_hand = [HOLD] * 5 + [5, 6, 7, 8, 9] + [105, 106, 107, 108, 109] + [205, 206, 207, 208, 209]
    assert out == by_hand and rt.delays == [5, 5, 5, 5]


def test_a_chunk_that_runs_out_holds_its_last_action():
    # d = 20 (400 ms): chunk 0 arrives at 20, past the 16 actions it holds -> hold until chunk 1 (requested at 20)
    out, rt = _run(400.0, 0, 24)
    assert out[:20] == [HOLD] * 20 and rt.idle_steps >= 20


def test_delay_steps_and_bad_settings():
    assert [delay_steps(x) for x in (0, 19.9, 20, 26, 114)] == [0, 0, 1, 1, 5]
    with pytest.raises(ValueError, match="latency"):
        delay_steps(-1)
    with pytest.raises(ValueError, match="lead"):
        RealTimePolicy(_policy(), latency_ms=10, lead=8)


def test_eval_realtime_reports_delays(tmp_path, capsys):
    demos = ensure_demos("transfer_cube", 2, 31, tmp_path / "demos", progress=False)[0].parent
    train_policy("transfer_cube", "cp", demos, tmp_path / "cp", progress=False)
    js = tmp_path / "rt.json"
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(tmp_path / "cp"), "--episodes", "1",
                "--steps", "20", "--json", str(js), "--no-progress", "--realtime", "--latency", "paper"]) == 0
    rt = json.loads(js.read_text())["realtime"]
    assert rt["latency_ms"] == 23.0 and rt["delay_steps"]["max"] == 1 and rt["delays_per_episode"] == [[1, 1, 1]]
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(tmp_path / "cp"), "--episodes", "1",
                "--json", str(js), "--overwrite", "--lead", "2"]) == 2
    assert "--realtime" in capsys.readouterr().err


@pytest.mark.parametrize("latency_ms,lead", [(0.0, 0), (30.0, 0), (50.0, 0), (100.0, 3), (170.0, 0), (250.0, 2)])
def test_timeline_replays_the_policy_bookkeeping(latency_ms, lead):
    """realtime.timeline (no policy) executes the same (chunk, index) at every step as RealTimePolicy."""
    from bikc_lite.realtime import timeline

    steps = 45
    out, rt = _run(latency_ms, lead, steps)
    horizon = get_preset("smoke").policy.horizon
    tl = timeline(delay_steps(latency_ms), rt.period, horizon, steps)
    # the numbered stand-in encodes chunk n, index i as 100 n + i; 'hold' before the first chunk arrives
    want = [HOLD if e is None else 100 * e[0] + e[1] for e in tl["executed"]]
    first = next(i for i, e in enumerate(tl["executed"]) if e is not None)
    assert out[:first] == want[:first] == [HOLD] * first
    # after that, an idle step repeats the last executed action, which the stand-in shows as that number
    last = None
    for o, e in zip(out[first:], tl["executed"][first:]):
        last = 100 * e[0] + e[1] if e is not None else last
        assert o == last
    assert tl["idle_steps"] == rt.idle_steps and sum(tl["dropped"]) == rt.dropped
    assert [d for _, d in [(a, b - a) for a, b in tl["requests"]]] == rt.delays


def test_timeline_by_hand():
    from bikc_lite.realtime import timeline

    tl = timeline([0, 3], period=4, chunk_len=6, steps=10)
    # request 0 at 0 (d = 0): indices 0..3; request 1 at 4 arrives at 7: chunk 0 goes on (4, 5, then it has
    # only 6 actions, so step 6 is idle); from 7 chunk 1 from index 3; request 2 at 8 (d = 3) arrives at 11
    assert tl["executed"] == [(0, 0), (0, 1), (0, 2), (0, 3), (0, 4), (0, 5), None, (1, 3), (1, 4), (1, 5)]
    assert tl["requests"] == [(0, 0), (4, 7), (8, 11)] and tl["idle_steps"] == 1 and tl["dropped"] == [0, 3, 3]
    with pytest.raises(ValueError, match="delays"):
        timeline([-1], 4, 6, 10)


def _from_arrival(delays, period, chunk_len, steps):
    """A common mistake: the new chunk starts at its index 0 on arrival (nothing is dropped)."""
    from bikc_lite.realtime import timeline

    tl = timeline(list(delays), period, chunk_len, steps)
    arrival = {k: b for k, (a, b) in enumerate(tl["requests"])}
    out = []
    for t, e in enumerate(tl["executed"]):
        out.append(None if e is None else (e[0], t - arrival[e[0]]))
    return out


def _no_wait(delays, period, chunk_len, steps):
    """Another: requests every `period` steps even while one is in flight (and the newest arrival wins)."""
    out, cur = [], None
    reqs = [(t, t + delays[min(k, len(delays) - 1)]) for k, t in enumerate(range(0, steps, period))]
    for t in range(steps):
        arrived = [k for k, (a, b) in enumerate(reqs) if b <= t]
        if arrived:
            cur = arrived[-1]
        out.append(None if cur is None or t - reqs[cur][0] >= chunk_len else (cur, t - reqs[cur][0]))
    return out


@pytest.mark.parametrize("broken", [_from_arrival, _no_wait])
def test_realtime_schedule_checker_contract(broken, capsys):
    from checker_contract import assert_checker_contract

    from bikc_lite import checks

    assert_checker_contract(checks.check_realtime_schedule, checks.reference_realtime_schedule, broken, capsys)


def _ensembling_policy():
    pol = _policy()
    pol.generator.open_loop_steps = pol.preset.policy.horizon  # an ACT-like generator: ensembling applies
    pol.temporal_ensemble = True
    assert pol.ensembling
    return pol


def test_ensembling_in_real_time_with_zero_delay_is_the_paused_ensemble():
    paused, rt = _ensembling_policy(), RealTimePolicy(_ensembling_policy(), latency_ms=0.0)
    obs = make_task("transfer_cube").reset(5)
    paused.reset(5)
    rt.reset(5)
    for _ in range(30):
        np.testing.assert_allclose(rt.select_action(obs), paused.select_action(obs), atol=1e-9)
    assert rt.delays == [0] * 30 and rt.idle_steps == 0


def test_ensembling_with_a_delay_averages_only_the_arrived_chunks():
    """d = 2: requests at 0, 2, 4, ...; chunk n (value 100 n + i at index i) arrives at 2 n + 2."""
    from bikc_lite.policies.act import ensemble_actions

    rt = RealTimePolicy(_ensembling_policy(), latency_ms=40.0)
    obs = make_task("transfer_cube").reset(5)
    q0 = np.asarray(obs["qpos"])
    m = rt.policy.preset.eval.ensemble_m
    got = [rt.select_action(obs)[0] for _ in range(8)]
    np.testing.assert_allclose(got[0], q0[0]) and np.testing.assert_allclose(got[1], q0[0])  # nothing has arrived
    for t in range(2, 8):
        arrived = [n for n in range(t) if 2 * n + 2 <= t]  # chunk n was requested at 2 n
        preds = np.array([[(100 * n + (t - 2 * n)) / 1000] for n in arrived])
        assert got[t] == pytest.approx(float(ensemble_actions(preds, m)[0]), abs=1e-6), t  # float32 chunks
    assert rt.delays == [2, 2, 2, 2] and rt.idle_steps == 2
    with pytest.raises(ValueError, match="lead must be 0"):
        RealTimePolicy(_ensembling_policy(), latency_ms=0.0, lead=1)


def _run_blocking(latency_ms, steps, ensembling=False):
    from bikc_lite.realtime import BlockingPolicy

    return _drive(BlockingPolicy(_ensembling_policy() if ensembling else _policy(), latency_ms=latency_ms), steps)


def test_blocking_holds_during_each_inference_and_drops_nothing():
    # d = 2 (50 ms); H_a = 8: hold 2, run chunk 0's actions 0..7, hold 2 (repeating action 7), chunk 1's 0..7, ...
    out, bp = _run_blocking(50.0, 24)
    by_hand = [HOLD, HOLD] + list(range(8)) + [7, 7] + list(range(100, 108)) + [107, 107] + [200, 201]
    assert out == by_hand
    assert bp.delays == [2, 2, 2] and bp.idle_steps == 6 and bp.episode_stats()["dropped_actions"] == 0
    paused, _ = _run_blocking(0.0, 24)  # d = 0 is the paused schedule
    assert paused == list(range(8)) + list(range(100, 108)) + list(range(200, 208))


def test_blocking_ensembling_holds_at_every_step():
    """ACT's temporal ensembling calls the network every step, so with d = 1 the arm moves every other step."""
    out, bp = _run_blocking(30.0, 10, ensembling=True)
    assert out[0] == HOLD and bp.delays == [1] * 5 and bp.idle_steps == 5
    moving = out[1::2]
    paused = _ensembling_policy()
    obs = make_task("transfer_cube").reset(5)
    paused.reset(5)
    want = [int(round(paused.select_action(obs)[0] * 1000)) for _ in range(5)]
    assert moving == want and out[2::2] == moving[:4]  # each hold repeats the action before it


def test_a_blocking_rollout_executes_the_task_steps_and_lasts_longer():
    """d = 2 per call, a call every 8 actions: 24 actions take 24 + 3 x 2 = 30 world steps."""
    from bikc_lite.evaluate import rollout
    from bikc_lite.realtime import BlockingPolicy

    bp = BlockingPolicy(_policy(), latency_ms=50.0)
    r = rollout(bp, make_task("transfer_cube"), 5, 24)
    assert len(r.rewards) == 30 and bp.executed == 24 and r.realtime["idle_steps"] == 6
    r0 = rollout(BlockingPolicy(_policy(), latency_ms=0.0), make_task("transfer_cube"), 5, 24)
    assert len(r0.rewards) == 24


class _Noisy(torch.nn.Module):
    """A stand-in generator whose chunks are each episode's own noise (row i from generator i)."""

    uses_keypose = False

    def __init__(self, spec, horizon):
        super().__init__()
        self.spec, self.horizon = spec, horizon
        self.w = torch.nn.Parameter(torch.zeros(1))

    def sample(self, obs, target_keypose=None, *, rng=None, steps=None):
        from bikc_lite.utils import randn

        rows = next(iter(obs.values())).shape[0]
        return 0.05 * randn((rows, self.horizon, 14), rng)


def _noisy_policy(ensembling=False):
    pol = _policy()
    pol.generator = _Noisy(pol.generator.spec, pol.preset.policy.horizon)
    if ensembling:
        pol.generator.open_loop_steps = pol.preset.policy.horizon
        pol.temporal_ensemble = True
    return pol


@pytest.mark.parametrize("wrap", ["async", "blocking"])
@pytest.mark.parametrize("ensembling", [False, True])
def test_fixed_latency_real_time_in_lockstep_is_each_episode_alone(wrap, ensembling):
    """A batched rollout of a real-time wrapper at a fixed latency runs every episode exactly as it
    runs alone: the same actions (so the same joints), delays, holds, dropped actions and length
    (a blocking episode ends once it has executed its steps)."""
    from bikc_lite.evaluate import rollout, rollout_batch
    from bikc_lite.realtime import BlockingPolicy

    def make():
        kind = RealTimePolicy if wrap == "async" else BlockingPolicy
        return kind(_noisy_policy(ensembling), latency_ms=50.0)  # d = 3

    seeds, steps = [5, 6, 7], 24
    alone = [rollout(make(), make_task("transfer_cube"), s, steps) for s in seeds]
    together = rollout_batch(make(), [make_task("transfer_cube") for _ in seeds], seeds, steps)
    for a, b in zip(alone, together):
        assert a.seed == b.seed and a.rewards == b.rewards and np.array_equal(a.qpos, b.qpos)
        assert a.realtime == b.realtime and len(a.latencies_ms) == len(b.latencies_ms)
        assert a.realtime["idle_steps"] > 0
    assert len(together[0].rewards) == (steps + together[0].realtime["idle_steps"] if wrap == "blocking" else steps)
    assert not np.array_equal(alone[0].qpos, alone[1].qpos)  # the seeds' episodes differ


def test_measured_real_time_is_never_batched(tmp_path):
    from bikc_lite.evaluate import rollout_batch

    with pytest.raises(ValueError, match="fixed --latency only"):
        rollout_batch(RealTimePolicy(_noisy_policy()), [make_task("transfer_cube")] * 2, [5, 6], 8)
