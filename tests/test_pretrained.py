"""Shipped policies: the manifest against its files, the half-precision copy, add / verify / reproduce."""

import argparse
import json
import shlex

import pytest
import torch

from bikc_lite import pretrained, pretrained_cli
from bikc_lite.__main__ import main as cli
from bikc_lite.config import get_preset
from bikc_lite.policies import load_policy
from bikc_lite.sim.demos import ensure_demos
from bikc_lite.train import add_arguments as train_arguments
from bikc_lite.train import train_policy
from bikc_lite.utils import file_digests


def test_every_shipped_policy_matches_its_manifest():
    # the files in the checkout: hashes, steps, results, no unlisted folder, under 40 MB
    assert pretrained.verify() == []
    m = pretrained.read_manifest()
    for e in m["policies"]:
        folder = pretrained.policy_dir(e["task"], e["policy"], order=e.get("order"))
        assert set(e["sha256"]) == set(pretrained.FILES)
        assert file_digests([folder / f for f in pretrained.FILES]) == e["sha256"]
        ev = json.loads((folder / "eval.json").read_text())
        # the quoted result is the evaluation's own count of successful episodes
        top = ev["stage_rewards"][-1]
        assert e["results"]["overall_success"] == pytest.approx(
            sum(r >= top for r in ev["max_reward_per_episode"]) / ev["episodes"])
        assert ev["seed"] == 1000 and ev["episodes"] == 50
        # evaluated with its preset's current evaluation rule (threshold, smoothing), as the notebooks load it
        want = get_preset(e["preset"]).eval
        assert (ev["keypose_threshold"], ev["action_smoothing"]) == (want.keypose_threshold, want.action_smoothing)
        assert json.loads((folder / "policy.json").read_text())["preset"]["eval"]["action_smoothing"] == want.action_smoothing


def test_each_manifest_command_is_a_valid_train_invocation():
    for e in pretrained.read_manifest()["policies"]:
        argv = shlex.split(e["command"].format(demos="D", out="O"))
        assert argv[:4] == ["python", "-m", "bikc_lite", "train"]
        p = argparse.ArgumentParser()
        train_arguments(p)
        args = p.parse_args(argv[4:])
        assert (args.task, args.policy, args.obs, args.seed) == (e["task"], e["policy"], e["obs"], e["seed"])
        dargv = shlex.split(e["demos"]["command"].format(demos="D"))
        assert dargv[3] == "demos" and dargv[dargv.index("--task") + 1] == e["task"]


def test_half_precision_copy_rounds_each_weight_and_loads_into_float32(tmp_path):
    src = tmp_path / "policy.pt"
    w = torch.randn(50, 7) * 3
    torch.save({"generator": {"w": w, "n": torch.tensor(4)}, "predictor": None}, src)
    pretrained.half_precision_copy(src, tmp_path / "half.pt")
    got = torch.load(tmp_path / "half.pt", weights_only=True)
    assert got["generator"]["w"].dtype == torch.float16 and got["generator"]["n"].dtype == torch.int64
    assert got["predictor"] is None
    # against float16 rounding done independently: relative error below 2^-11
    assert torch.equal(got["generator"]["w"].float(), w.to(torch.float16).float())
    assert float(((got["generator"]["w"].float() - w).abs() / w.abs()).max()) <= 2 ** -11
    lin = torch.nn.Linear(7, 50, bias=False)
    lin.load_state_dict({"weight": got["generator"]["w"]})
    assert lin.weight.dtype == torch.float32


def test_int8_quantization_against_the_closed_form():
    """q = round(w / s_c), s_c = max|w_c| / 127 per output channel; |q s_c - w| <= s_c / 2; zero channels stay zero."""
    from bikc_lite.policies.policy import dequantize_state, quantize_state, quantize_tensor

    g = torch.Generator().manual_seed(3)
    w = torch.randn(6, 8, 8, generator=g) * torch.tensor([0.01, 1, 10, 100, 0.5, 0.0]).view(6, 1, 1)
    q, s = quantize_tensor(w)
    assert q.dtype == torch.int8 and s.shape == (6,)
    brute = torch.stack([w[c].abs().max() / 127 for c in range(6)])
    brute[5] = 1.0  # an all-zero channel gets scale 1 (nothing to divide by)
    assert torch.allclose(s, brute)
    assert int(q.abs().max()) == 127 and torch.all(q[5] == 0)
    err = (q.float() * s.view(6, 1, 1) - w).abs()
    assert torch.all(err <= s.view(6, 1, 1) / 2 * (1 + 1e-5))
    state = {"generator": {"conv": w, "bias": torch.randn(6, generator=g), "steps": torch.tensor(7),
                           "head.weight": w.clone(), "unet.final.1.weight": w.clone()}, "predictor": None}
    packed = quantize_state(state)
    assert packed["generator"]["conv"].dtype == torch.int8 and packed["generator"]["bias"].dtype == torch.float16
    # the output layers stay float16 (their rounding reaches the actions undamped)
    assert packed["generator"]["head.weight"].dtype == torch.float16
    assert packed["generator"]["unet.final.1.weight"].dtype == torch.float16
    assert quantize_state(state, keep=())["generator"]["head.weight"].dtype == torch.int8
    assert packed["generator"]["steps"].dtype == torch.int64 and packed["predictor"] is None
    back = dequantize_state(packed)
    assert set(back) == {"generator", "predictor"} and back["generator"]["conv"].dtype == torch.float32
    assert torch.allclose(back["generator"]["conv"], q.float() * s.view(6, 1, 1))
    assert dequantize_state(state) is state  # a float checkpoint passes through


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    base = tmp_path_factory.mktemp("ship")
    demos = ensure_demos("transfer_cube", 2, 7, base / "demos", progress=False)[0].parent
    train_policy("transfer_cube", "cp", demos, base / "run", progress=False)
    return base


def test_add_then_verify_and_each_kind_of_damage_is_found(smoke_run, tmp_path):
    root = tmp_path / "pretrained"
    e = pretrained.add(smoke_run / "run", machine="test", root=root, episodes=2, second_seed=None, half=True)
    assert pretrained.verify(root) == [] and e["weights"].startswith("float16")
    assert e["demos"]["seeds"] == [7, 8] and e["steps"]["generator"] > 0
    # the shipped copy acts like the run up to half-precision rounding of the weights
    ship = load_policy(root / "transfer_cube" / "cp")
    orig = load_policy(smoke_run / "run")
    for a, b in zip(ship.generator.parameters(), orig.generator.parameters()):
        assert torch.equal(a, b.detach().to(torch.float16).float())
    # the command line reads the same manifest
    assert "transfer_cube" in "\n".join(pretrained_cli.table_rows(root))
    # a changed byte, a changed result, an unlisted policy: each is named
    pt = root / "transfer_cube" / "cp" / "policy.pt"
    data = bytearray(pt.read_bytes())
    data[-1] ^= 1
    pt.write_bytes(bytes(data))
    assert any("policy.pt has changed" in p for p in pretrained.verify(root))
    pretrained.add(smoke_run / "run", machine="test", root=root, episodes=2, second_seed=None)  # replaced in place
    assert pretrained.verify(root) == [] and len(pretrained.read_manifest(root)["policies"]) == 1
    from bikc_lite.policies.policy import INT8_KEEP

    e8 = pretrained.add(smoke_run / "run", machine="test", root=root, episodes=2, second_seed=None, storage="int8")
    assert e8["weights"].startswith("int8") and pretrained.verify(root) == []
    ship8 = load_policy(root / "transfer_cube" / "cp")
    for (name, a), b in zip(ship8.generator.named_parameters(), orig.generator.parameters()):
        b = b.detach()
        if b.dim() >= 2 and b.numel() >= 256 and not name.startswith(INT8_KEEP):  # int8: within half a step
            step = b.abs().reshape(b.shape[0], -1).amax(1) / 127
            assert torch.all((a - b).abs() <= step.view((-1,) + (1,) * (b.dim() - 1)) / 2 + 1e-6), name
        else:
            assert torch.equal(a, b.to(torch.float16).float()), name
    m = pretrained.read_manifest(root)
    m["policies"][0]["results"]["overall_success"] = 0.99
    pretrained.manifest_path(root).write_text(json.dumps(m))
    assert any("overall success" in p for p in pretrained.verify(root))
    m["policies"] = []
    pretrained.manifest_path(root).write_text(json.dumps(m))
    assert any("does not list" in p for p in pretrained.verify(root))


def test_add_records_demos_as_regenerated_never_a_copy_with_stored_keyposes(smoke_run, tmp_path):
    import shutil

    import h5py

    from bikc_lite.data import read_keyposes, write_keyposes

    clean = smoke_run / "demos"
    annotated = tmp_path / "annotated"
    shutil.copytree(clean, annotated)
    first = sorted(annotated.glob("*.hdf5"))[0]
    write_keyposes(first, [3], [4], [4], {"threshold": 0.1})
    assert read_keyposes(first) is not None and file_digests([first]) != file_digests([clean / first.name])
    # a run that trained on the annotated copy (its train.json names it)
    run = tmp_path / "run"
    shutil.copytree(smoke_run / "run", run)
    rep = json.loads((run / "train.json").read_text())
    rep["demos"] = str(annotated)
    (run / "train.json").write_text(json.dumps(rep))
    root = tmp_path / "pretrained"
    with pytest.raises(ValueError, match=r"data added after recording in 1 of its 2 episode files.*--demos"):
        pretrained.add(run, machine="test", root=root, episodes=1, second_seed=None)
    assert not (root / "transfer_cube" / "cp").exists()
    # a folder that records something else is refused, naming the dataset
    changed = tmp_path / "changed"
    shutil.copytree(clean, changed)
    with h5py.File(changed / first.name, "r+") as f:
        f["action"][0, 0] += 1e-3
    with pytest.raises(ValueError, match=r"not the recording the run trained on.*dataset '/action' differs"):
        pretrained.shipped_demos(annotated, changed)
    with pytest.raises(ValueError, match="other episode files"):
        pretrained.shipped_demos(annotated, tmp_path / "run")
    with h5py.File(changed / first.name, "r+") as f:   # the arrays back as recorded, one root attribute changed
        f["action"][0, 0] -= 1e-3
        f.attrs["seed"] = 99
    with pytest.raises(ValueError, match=r"the attributes of '/' differ"):
        pretrained.shipped_demos(annotated, changed)
    no_summary = tmp_path / "no_summary"
    shutil.copytree(clean, no_summary)
    (no_summary / "summary.json").unlink()
    with pytest.raises(ValueError, match="summary.json is not the one of"):   # it names the order and seeds
        pretrained.shipped_demos(annotated, no_summary)
    emptied = tmp_path / "emptied"   # keyposes deleted again: the bytes are still not the regenerated ones
    shutil.copytree(annotated, emptied)
    with h5py.File(emptied / first.name, "r+") as f:
        del f["extra/keyposes"]
    with pytest.raises(ValueError, match="data added after recording in 1 of its 2"):
        pretrained.shipped_demos(emptied)
    # the same recordings without the stored keyposes: shipped, with the regenerated files' sha256
    e = pretrained.add(run, machine="test", root=root, episodes=1, second_seed=None, demos=clean)
    assert e["demos"]["sha256"] == file_digests(sorted(clean.glob("*.hdf5")))
    assert pretrained.verify(root) == []


def test_add_refuses_to_replace_a_folder_holding_other_files(smoke_run, tmp_path):
    root = tmp_path / "pretrained"
    mine = root / "transfer_cube" / "cp" / "my_notes.txt"
    mine.parent.mkdir(parents=True)
    mine.write_text("keep me")
    with pytest.raises(FileExistsError, match="my_notes.txt"):
        pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    assert mine.read_text() == "keep me"


def test_unknown_shipped_policy_names_what_is_shipped(tmp_path):
    with pytest.raises(ValueError, match="shipped: none"):
        pretrained.entry("insertion", "bikc", root=tmp_path)


def test_verify_command_fails_on_a_damaged_manifest(tmp_path, monkeypatch, capsys):
    (tmp_path / "MANIFEST.json").write_text("{not json")
    monkeypatch.setattr(pretrained, "ROOT", tmp_path)
    assert cli(["pretrained", "verify"]) == 2
    assert "not valid JSON" in capsys.readouterr().err


@pytest.mark.slow
def test_reproduce_retrains_the_shipped_policy_from_its_manifest(smoke_run, tmp_path, monkeypatch, capsys):
    root = tmp_path / "pretrained"
    e = pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    monkeypatch.setattr(pretrained, "ROOT", root)
    monkeypatch.setenv("OMP_NUM_THREADS", str(torch.get_num_threads()))  # the same float sums as the original
    out = tmp_path / "again"
    assert cli(["pretrained", "reproduce", "--task", "transfer_cube", "--policy", "cp", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "differ" not in text  # the regenerated demos are byte-identical to the recorded ones
    assert file_digests(sorted((out / "demos").glob("*.hdf5"))) == e["demos"]["sha256"]
    a = torch.load(root / "transfer_cube" / "cp" / "policy.pt", weights_only=True)["generator"]
    b = torch.load(out / "policy" / "policy.pt", weights_only=True)["generator"]
    assert a.keys() == b.keys()
    worst = max(float((a[k].float() - b[k].float()).abs().max()) for k in a)
    assert worst < 1e-5, worst
    with pytest.raises(FileExistsError, match="already holds"):
        pretrained.reproduce("transfer_cube", "cp", out, root=root)


def test_a_policy_of_two_order_demos_ships_beside_the_standard_one(tmp_path):
    demos = ensure_demos("insertion", 2, 0, tmp_path / "insertion_order_both", order="both", progress=False)[0].parent
    train_policy("insertion", "cp", demos, tmp_path / "run", progress=False)
    root = tmp_path / "pretrained"
    e = pretrained.add(tmp_path / "run", machine="test", root=root, episodes=2, second_seed=None)
    assert e["order"] == "both" and "--order both" in e["demos"]["command"]
    assert (root / "insertion_order_both" / "cp" / "policy.pt").is_file() and not (root / "insertion").exists()
    assert sum(e["results"]["modes"].values()) == 2  # the grasp-order histogram of the 2 evaluated episodes
    assert pretrained.verify(root) == []
    assert pretrained.available(root) == [] and pretrained.available(root, order="both") == [("insertion", "cp")]
    with pytest.raises(ValueError, match="no shipped policy"):
        pretrained.entry("insertion", "cp", root)  # the standard-demo policy is another entry
    policy, got = pretrained.load("insertion", "cp", root=root, order="both")
    assert got == e and policy.kind == "cp"


def test_add_interrupted_during_its_evaluation_leaves_the_shipped_policy_as_it_was(smoke_run, tmp_path, monkeypatch):
    """Reliability review (bde19e7), medium: `pretrained add` overwrote the shipped weights before the new
    run was evaluated, so Ctrl-C left a shipped folder that failed `verify`. The copy is now staged,
    evaluated, then swapped in with the manifest."""
    import hashlib

    from bikc_lite import evaluate

    root = tmp_path / "pretrained"
    pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    files = sorted(p for p in root.rglob("*") if p.is_file())
    before = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(evaluate, "evaluate_policy", interrupted)
    with pytest.raises(KeyboardInterrupt):
        pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None, storage="int8")
    after = {p: hashlib.sha256(p.read_bytes()).hexdigest() for p in files}
    assert after == before and pretrained.verify(root) == []
    monkeypatch.undo()
    e = pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None, storage="int8")
    assert e["weights"].startswith("int8") and pretrained.verify(root) == []
    assert not [p for p in (root / "transfer_cube").iterdir() if p.name.startswith(".")]  # no staging left


def test_reproduce_after_an_interrupted_recording_and_into_a_path_with_spaces(smoke_run, tmp_path, monkeypatch, capsys):
    """Reliability review (bde19e7), medium and low: an interrupted `reproduce` was rerun on its partial demo
    set (and started training on it); `--out` with a space was re-split. Now a partial set of its own is
    regenerated, a partial --demos is refused, and every path stays one argument."""
    import shutil
    import subprocess

    root = tmp_path / "pretrained"
    e = pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    monkeypatch.setattr(pretrained, "ROOT", root)
    calls = []
    monkeypatch.setattr(subprocess, "call", lambda argv, **k: calls.append(argv) or 0)
    out = tmp_path / "with space" / "it's here"
    (out / "demos").mkdir(parents=True)
    src = sorted((smoke_run / "demos").glob("episode_*.hdf5"))
    shutil.copy(src[0], out / "demos" / src[0].name)  # one episode of two, no summary: an interrupted run
    assert pretrained.reproduce("transfer_cube", "cp", out, root=root) == 0
    demos_cmd, train_cmd = calls
    assert "--overwrite" in demos_cmd and str(out / "demos") in demos_cmd  # regenerated, one argument
    assert str(out / "policy") in train_cmd and str(out / "demos") in train_cmd
    assert "regenerating" in capsys.readouterr().out
    calls.clear()
    with pytest.raises(ValueError, match="incomplete demo set"):
        pretrained.reproduce("transfer_cube", "cp", tmp_path / "x", root=root, demos=out / "demos")
    assert calls == []
    assert pretrained.demo_folder_state(smoke_run / "demos", e) == "complete"


@pytest.mark.parametrize("edit, needle", [
    (lambda e: e.update(task="../../../tmp"), "not followed"),
    (lambda e: e.update(command=e["command"] + " --set train.lr=1"), "not the train command"),
    (lambda e: e["demos"].update(command=e["demos"]["command"] + " --noise 0.05"), "not this project's demos command"),
])
def test_an_edited_manifest_entry_is_named_and_never_followed(smoke_run, tmp_path, monkeypatch, edit, needle):
    """Reliability review (bde19e7), low: manifest entries pointing outside data/pretrained, or whose
    command was edited, were followed by verify and reproduce."""
    import subprocess

    root = tmp_path / "pretrained"
    pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    m = pretrained.read_manifest(root)
    edit(m["policies"][0])
    pretrained.manifest_path(root).write_text(json.dumps(m))
    assert any(needle in p for p in pretrained.verify(root))
    monkeypatch.setattr(subprocess, "call", lambda *a, **k: pytest.fail("an edited entry's command was run"))
    e = m["policies"][0]
    if e["task"] == "transfer_cube":
        with pytest.raises(ValueError, match="pretrained verify"):
            pretrained.reproduce("transfer_cube", "cp", tmp_path / "again", root=root)


def test_docs_shipped_table_is_the_manifest():
    """docs/shipped.md holds the table `pretrained list --markdown` prints; regenerate it when the manifest changes."""
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "shipped.md").read_text()
    begin, end = text.index(pretrained_cli.GENERATED_BEGIN), text.index(pretrained_cli.GENERATED_END)
    block = text[begin + len(pretrained_cli.GENERATED_BEGIN):end].strip()
    assert block == pretrained_cli.markdown_table(), (
        "docs/shipped.md is out of date: paste the output of `python -m bikc_lite pretrained list --markdown` "
        "between its generated markers")


def test_remove_drops_the_entry_and_the_folder_and_refuses_a_folder_with_other_files(smoke_run, tmp_path):
    root = tmp_path / "shipped"
    pretrained.add(smoke_run / "run", machine="test", root=root, episodes=1, second_seed=None)
    folder = pretrained.policy_dir("transfer_cube", "cp", root)
    (folder / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="notes.txt"):
        pretrained.remove("transfer_cube", "cp", root=root)
    assert pretrained.available(root) == [("transfer_cube", "cp")] and (folder / "notes.txt").exists()
    (folder / "notes.txt").unlink()
    e = pretrained.remove("transfer_cube", "cp", root=root)
    assert e["policy"] == "cp" and pretrained.available(root) == [] and not folder.exists()
    assert pretrained.verify(root) == []
    with pytest.raises(ValueError, match="no shipped policy"):
        pretrained.remove("transfer_cube", "cp", root=root)


def test_add_refuses_a_demo_order_that_would_name_a_folder_outside_the_shipped_tree(smoke_run, tmp_path):
    """Reliability review (a52b7e6), high: the shipped folder's name came from the demos' summary.json "order"
    unchecked, so '../../../runs/transfer_cube' renamed and deleted a checkpoint outside data/pretrained."""
    import json
    import shutil

    demos = tmp_path / "demos"
    shutil.copytree(smoke_run / "demos", demos)
    train_policy("transfer_cube", "cp", demos, tmp_path / "run", progress=False)
    summary = json.loads((demos / "summary.json").read_text())
    summary["order"] = "../../../victim"
    (demos / "summary.json").write_text(json.dumps(summary))
    victim = tmp_path / "victim" / "cp"
    victim.mkdir(parents=True)
    (victim / "policy.pt").write_bytes(b"a user's checkpoint")
    root = tmp_path / "a" / "b" / "pretrained"
    with pytest.raises(ValueError, match="is not one of A, B, both"):
        pretrained.add(tmp_path / "run", machine="test", root=root, episodes=1, second_seed=None)
    assert (victim / "policy.pt").read_bytes() == b"a user's checkpoint" and not root.exists()
    with pytest.raises(ValueError, match="is not one of A, B, both"):
        pretrained.folder_name("insertion", "../x")


def test_a_predictor_trained_beside_a_shipped_generator_ships_with_both_commands(tmp_path, monkeypatch, capsys):
    import shlex

    from bikc_lite.train_keypose import train_predictor_only

    demos = ensure_demos("transfer_cube", 2, 7, tmp_path / "demos", progress=False)[0].parent
    train_policy("transfer_cube", "bikc", demos, tmp_path / "gen", progress=False)
    train_predictor_only(tmp_path / "gen", demos, tmp_path / "run", progress=False,
                         assignments=["policy.predictor_head=bins", "policy.predictor_bins=2"])
    root = tmp_path / "pretrained"
    e = pretrained.add(tmp_path / "run", machine="test", root=root, episodes=1, second_seed=None)
    gen_cmd = shlex.split(e["command"])
    assert "--predictor-only" not in gen_cmd and not any("predictor_head" in t for t in gen_cmd)
    pred = shlex.split(e["predictor_command"])
    assert pred[pred.index("--from") + 1] == "{generator}" and "policy.predictor_head=bins" in pred
    assert pretrained.verify(root) == []
    from bikc_lite.pretrained_cli import markdown_table

    assert "predictor `policy.predictor_head=bins` `policy.predictor_bins=2`" in markdown_table(root)
    # an edited predictor command is found, like an edited train command
    m = json.loads((root / "MANIFEST.json").read_text())
    m["policies"][0]["predictor_command"] = e["predictor_command"].replace("predictor_bins=2", "predictor_bins=3")
    (root / "MANIFEST.json").write_text(json.dumps(m))
    assert any("is not the train command" in p for p in pretrained.verify(root))
    # reproduce runs the generator's command, then the predictor's beside it
    m["policies"][0]["predictor_command"] = e["predictor_command"]
    (root / "MANIFEST.json").write_text(json.dumps(m))
    calls = []
    monkeypatch.setattr("subprocess.call", lambda argv, **k: calls.append(argv[3:]) or 0)
    monkeypatch.setattr(pretrained, "ROOT", root)
    out = tmp_path / "again"
    assert pretrained.reproduce("transfer_cube", "bikc", out, root=root, demos=demos) == 0
    assert calls[0][0] == "train" and "--predictor-only" not in calls[0] and str(out / "generator") in calls[0]
    assert "--predictor-only" in calls[1] and calls[1][calls[1].index("--from") + 1] == str(out / "generator")
    assert calls[1][calls[1].index("--out") + 1] == str(out / "policy")
