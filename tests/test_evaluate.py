"""Closed-loop evaluation: the stage arithmetic, an oracle replay, the command's schema and refusals."""

import json

import numpy as np
import pytest

from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.data import read_episode
from bikc_lite.evaluate import evaluate_policy, stage_rates
from bikc_lite.aloha import task_spec
from bikc_lite.sim.demos import ensure_demos

NAMES = ("a", "b", "c")


def test_stage_rates_hand_computed():
    # levels 1, 2, 4; episodes' max rewards: 0, 1, 2, 2, 4 -> reached a: 4, b: 3, c: 1 of 5
    cond, cum, overall = stage_rates([0, 1, 2, 2, 4], (1, 2, 4), NAMES)
    assert cond == pytest.approx({"a": 4 / 5, "b": 3 / 4, "c": 1 / 3})
    assert cum == pytest.approx({"a": 4 / 5, "b": 3 / 5, "c": 1 / 5})
    assert overall == pytest.approx(1 / 5) == pytest.approx(np.prod(list(cond.values())))


def test_stage_rates_zero_attempts():
    cond, cum, overall = stage_rates([0, 0, 1], (1, 2, 4), NAMES)
    assert cond == {"a": pytest.approx(1 / 3), "b": 0.0, "c": None}  # nobody attempted stage c
    assert cum == {"a": pytest.approx(1 / 3), "b": 0.0, "c": 0.0} and overall == 0.0
    with pytest.raises(ValueError, match="no episodes"):
        stage_rates([], (1, 2, 4), NAMES)


class ReplayPolicy:
    """The 'oracle': replays a recorded demo's actions open loop."""

    obs_mode, kind, device = "state", "replay", "cpu"

    def __init__(self, actions):
        self.actions = actions

    def reset(self, seed=None):
        self.t = 0
        self.latencies_ms = []

    def select_action(self, obs):
        self.t += 1
        return self.actions[min(self.t - 1, len(self.actions) - 1)]


@pytest.fixture(scope="module")
def transfer_demo(tmp_path_factory):
    return ensure_demos("transfer_cube", 1, 7, tmp_path_factory.mktemp("demos") / "transfer_cube", progress=False)


def test_oracle_replay_reaches_success(transfer_demo):
    ep = read_episode(transfer_demo[0], images=False)
    report, rollouts = evaluate_policy(ReplayPolicy(ep.action), "transfer_cube", 1, seed=ep.seed,
                                       steps=len(ep.action), progress=False)
    assert report["overall_success"] == 1.0 and report["max_reward_per_episode"] == [4]
    assert report["stage_names"] == list(task_spec("transfer_cube").stage_names)
    assert rollouts[0].rewards == ep.rewards.tolist()  # the same physics as the recording
    # on a seed whose cube lies 8+ cm away the blind replay must not succeed
    from bikc_lite.sim import sample_object_poses

    here = sample_object_poses("transfer_cube", ep.seed)[:2]
    far = next(s for s in range(100, 10_000)
               if np.linalg.norm(sample_object_poses("transfer_cube", s)[:2] - here) > 0.08)
    other, _ = evaluate_policy(ReplayPolicy(ep.action), "transfer_cube", 1, seed=far,
                               steps=len(ep.action), progress=False)
    assert other["overall_success"] == 0.0


def test_frame_stride_keeps_every_sth_frame(transfer_demo):
    """frame_stride s records the frames of steps 0, s, 2s, ...: the same images a stride-1
    recording has at those steps (the physics is deterministic), and nothing in between."""
    ep = read_episode(transfer_demo[0], images=False)
    run = lambda s: evaluate_policy(ReplayPolicy(ep.action), "transfer_cube", 1, seed=ep.seed, steps=13, videos=1,
                                    video_size=(48, 64), frame_stride=s, progress=False)[1][0]
    every, fourth = run(1), run(4)
    assert len(every.frames) == 13 and len(fourth.frames) == 4  # steps 0, 4, 8, 12
    assert all(np.array_equal(a, b) for a, b in zip(fourth.frames, every.frames[::4]))
    assert fourth.rewards == every.rewards
    with pytest.raises(ValueError, match="frame_stride must be a whole number >= 1, got 0"):
        run(0)


@pytest.fixture(scope="module")
def smoke_checkpoint(transfer_demo, tmp_path_factory):
    from bikc_lite.train import train_policy

    out = tmp_path_factory.mktemp("ck") / "bikc"
    more = ensure_demos("transfer_cube", 2, 7, transfer_demo[0].parent, progress=False)
    train_policy("transfer_cube", "bikc", more[0].parent, out, preset=get_preset("smoke"), progress=False)
    return out


def test_eval_command_schema(smoke_checkpoint, tmp_path):
    out = tmp_path / "ev.json"
    rc = cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "2",
              "--steps", "24", "--json", str(out), "--no-progress"])
    assert rc == 0
    r = json.loads(out.read_text())
    for key in ("task", "policy", "checkpoint", "episodes", "seed", "obs", "stage_names", "stage_success",
                "stage_success_cumulative", "overall_success", "max_reward_per_episode", "latency_ms",
                "duration_s", "mujoco_version", "torch_version", "device"):
        assert key in r, key
    assert r["policy"] == "bikc" and r["episodes"] == 2 and len(r["max_reward_per_episode"]) == 2
    lat = r["latency_ms"]
    assert set(lat) == {"n", "mean", "p50", "p95", "max"} and 0 < lat["mean"] <= lat["max"]
    assert lat["p50"] <= lat["p95"] <= lat["max"]
    # every call after the warm-up is counted once, either with or without a keypose prediction
    by = r["latency_ms_by_call"]
    calls = 2 * 24 // get_preset("smoke").policy.action_horizon
    assert lat["n"] == by["with_keypose"]["n"] + by["without_keypose"]["n"] == calls - 1
    # BiKC predicts a keypose at each episode's first call (the first, a warm-up, is left out) and at each switch
    assert by["with_keypose"]["n"] >= 1
    assert set(r["stage_success"]) == set(task_spec("transfer_cube").stage_names)
    assert r["chunks_per_episode"] == 24 / get_preset("smoke").policy.action_horizon


def test_eval_refuses_wrong_task_and_demo_seeds(smoke_checkpoint, tmp_path, capsys):
    out = tmp_path / "x.json"
    assert cli(["eval", "--task", "insertion", "--checkpoint", str(smoke_checkpoint), "--episodes", "1",
                "--json", str(out)]) == 2
    assert "checkpoint is for task 'transfer_cube'" in capsys.readouterr().err
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "3",
                "--seed", "6", "--json", str(out)]) == 2
    assert "demonstration seeds" in capsys.readouterr().err
    assert not out.exists()


def test_per_row_generators_draw_what_each_would_draw_alone():
    import torch

    from bikc_lite.utils import randn

    rows = randn((3, 4, 2), [torch.Generator().manual_seed(s) for s in (5, 6, 7)])
    for i, s in enumerate((5, 6, 7)):
        assert torch.equal(rows[i:i + 1], torch.randn((1, 4, 2), generator=torch.Generator().manual_seed(s)))
    assert torch.equal(randn((2, 3), torch.Generator().manual_seed(1)),
                       torch.randn((2, 3), generator=torch.Generator().manual_seed(1)))
    with pytest.raises(ValueError, match="2 generators for a batch of 3"):
        randn((3, 2), [torch.Generator(), torch.Generator()])


@pytest.mark.parametrize("kind", ["bikc", "dp"])
def test_batched_rollouts_match_one_at_a_time(kind, transfer_demo, tmp_path):
    """Batched episodes see the same noise, targets and switches as unbatched ones; the chunks of a
    batched call agree with batch-1 calls to float rounding, so over a short rollout the joint
    trajectories agree to well under a millimetre-scale joint error."""
    from bikc_lite.policies import load_policy
    from bikc_lite.train import train_policy

    more = ensure_demos("transfer_cube", 2, 7, transfer_demo[0].parent, progress=False)
    out = tmp_path / kind
    train_policy("transfer_cube", kind, more[0].parent, out, preset=get_preset("smoke"), progress=False)
    pol = load_policy(out)
    one, r1 = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=30, progress=False)
    bat, rb = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=30, progress=False, batch=2, videos=1)
    assert [r.seed for r in rb] == [1000, 1001, 1002] and bat["batch"] == 2 and "latency_note" in bat
    for a, b in zip(r1, rb):
        assert len(a.rewards) == len(b.rewards) == 30
        assert len(a.latencies_ms) == len(b.latencies_ms)  # a chunk at the same steps
        assert np.abs(a.qpos - b.qpos).max() < 1e-3
        assert [s for s, _, _ in a.targets] == [s for s, _, _ in b.targets]
    assert len(rb[0].frames) == 30 and not rb[1].frames  # videos=1: the first episode only
    # the episodes differ from each other, so agreeing with their unbatched selves is not trivial
    if kind == "bikc":
        assert np.abs(r1[1].qpos - r1[2].qpos).max() > 1e-3


def test_batched_eval_refuses_realtime(smoke_checkpoint, tmp_path, capsys):
    out = tmp_path / "rt.json"
    rc = cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "2",
              "--steps", "16", "--json", str(out), "--realtime", "--batch", "2", "--no-progress"])
    err = capsys.readouterr().err
    assert rc == 2 and "--batch applies to paused evaluation and to a fixed --latency only" in err
    assert not out.exists()
    rc = cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "2",
              "--steps", "16", "--json", str(out), "--batch", "0", "--no-progress"])
    assert rc == 2 and "--batch must be a whole number of episodes >= 1" in capsys.readouterr().err


def test_eval_batches_the_whole_block_by_default_and_one_episode_in_real_time(smoke_checkpoint, tmp_path, capsys):
    import json

    from bikc_lite.evaluate import AUTO_BATCH

    def run(*extra):
        out = tmp_path / f"r{len(list(tmp_path.iterdir()))}.json"
        rc = cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "3",
                  "--steps", "16", "--json", str(out), "--no-progress", *extra])
        assert rc == 0
        return json.loads(out.read_text())["batch"], capsys.readouterr().out

    batch, printed = run()
    assert batch == 3 and "latency per batched call (3 episodes in lockstep" in printed
    assert run("--batch", "1")[0] == 1 and "latency per chunk:" in run("--batch", "1")[1]
    assert run("--batch", "2")[0] == 2
    assert run("--realtime")[0] == 1  # each call's measured latency: one robot at a time
    assert run("--realtime", "--latency", "10")[0] == 3  # a fixed latency does not depend on the CPU
    assert run("--realtime", "--blocking", "--latency", "paper", "--batch", "2")[0] == 2
    assert AUTO_BATCH["state"] >= 50  # a 50-seed block in one batch


def test_sampling_steps_sets_the_network_calls_per_chunk(smoke_checkpoint, tmp_path, capsys):
    from bikc_lite.policies import load_policy

    pol = load_policy(smoke_checkpoint)
    for k in (1, 2, 4):
        pol.sampling_steps = k
        c0 = pol.generator.calls
        rep, ro = evaluate_policy(pol, "transfer_cube", 1, seed=1000, steps=16, progress=False)
        assert pol.generator.calls - c0 == k * len(ro[0].latencies_ms)
    out = tmp_path / "k2.json"
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "1",
                "--steps", "16", "--json", str(out), "--sampling-steps", "2", "--no-progress"]) == 0
    assert json.loads(out.read_text())["sampling_steps"] == 2
    assert cli(["eval", "--task", "transfer_cube", "--checkpoint", str(smoke_checkpoint), "--episodes", "1",
                "--json", str(tmp_path / "k0.json"), "--sampling-steps", "0", "--no-progress"]) == 2
    assert "--sampling-steps must be a whole number" in capsys.readouterr().err


@pytest.mark.slow
def test_parallel_workers_give_the_rollouts_of_one_process(smoke_checkpoint):
    from bikc_lite.policies import load_policy

    import torch

    pol = load_policy(smoke_checkpoint)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # the workers' thread count: the same float sums
    try:
        one, r1 = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=20, progress=False)
    finally:
        torch.set_num_threads(threads)
    par, rp = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=20, progress=False, workers=2, videos=2)
    assert [r.seed for r in rp] == [1000, 1001, 1002] and par["workers"] == 2
    assert par["max_reward_per_episode"] == one["max_reward_per_episode"]
    for a, b in zip(r1, rp):  # the same process-independent arithmetic at one thread: the same episodes
        assert np.allclose(a.qpos, b.qpos, atol=1e-6) and a.rewards == b.rewards
    assert [bool(r.frames) for r in rp] == [True, True, False]  # the first two seeds' videos, across workers
    with pytest.raises(ValueError, match="--workers must be a whole number"):
        evaluate_policy(pol, "transfer_cube", 2, seed=1000, steps=5, progress=False, workers=0)


def test_timed_episodes_take_the_times_from_episodes_run_one_at_a_time(smoke_checkpoint):
    from bikc_lite.evaluate import TIME_KEYS
    from bikc_lite.policies import load_policy

    pol = load_policy(smoke_checkpoint)
    bat, rb = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=24, progress=False, batch=3)
    timed, rt = evaluate_policy(pol, "transfer_cube", 3, seed=1000, steps=24, progress=False, batch=3, timed_episodes=2)
    one, r1 = evaluate_policy(pol, "transfer_cube", 2, seed=1000, steps=24, progress=False)
    # success and rollouts are the batched run's; the times count the calls of two unbatched episodes
    assert timed["max_reward_per_episode"] == bat["max_reward_per_episode"] and len(rt) == 3
    assert timed["timed_episodes"] == 2 and "one at a time" in timed["latency_note"]
    assert timed["latency_ms"]["n"] == one["latency_ms"]["n"] == sum(len(r.latencies_ms) for r in r1) - 1
    assert bat["latency_ms"]["n"] == sum(len(r.latencies_ms) for r in rb) - 1 != timed["latency_ms"]["n"]
    assert set(TIME_KEYS) <= set(timed) and "timed_episodes" not in bat
    with pytest.raises(ValueError, match="timed_episodes must be a whole number >= 0"):
        evaluate_policy(pol, "transfer_cube", 1, seed=1000, steps=4, progress=False, timed_episodes=-1)
