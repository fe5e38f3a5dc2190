"""Every shipped demo set regenerates: episode 0 of each, recorded by the manifest's own demos
command, has the sha256 the manifest recorded for the file the shipped policy learned from."""

import argparse
import json
import shlex

import pytest

from bikc_lite import pretrained
from bikc_lite.sim import demos as demos_mod
from bikc_lite.utils import file_digests


def _demo_sets():
    manifest = json.loads(pretrained.manifest_path().read_text())
    seen = {}
    for e in manifest["policies"]:
        d = e["demos"]
        seen.setdefault(d["command"], (e["task"], d["sha256"]["episode_0.hdf5"]))
    return sorted(seen.items())


@pytest.mark.parametrize("command,task_sha", _demo_sets(), ids=lambda v: v if isinstance(v, str) else v[0])
def test_first_episode_of_each_shipped_demo_set_regenerates_byte_for_byte(command, task_sha, tmp_path):
    task, want = task_sha
    parser = argparse.ArgumentParser()
    demos_mod.add_arguments(parser)
    argv = shlex.split(command.format(demos=tmp_path / "d"))[4:]  # drop 'python -m bikc_lite demos'
    args = parser.parse_args(argv + ["--episodes", "1", "--no-progress"])
    assert demos_mod.main(args) == 0
    got = file_digests([tmp_path / "d" / "episode_0.hdf5"])["episode_0.hdf5"]
    assert got == want, f"{command!r}: episode 0 regenerated with sha256 {got[:16]}..., the manifest has {want[:16]}..."
