"""Tests of the episode files: round trip, ACT-layout files, clear errors, atomic writes, extras."""

from __future__ import annotations

import os

import h5py
import mujoco
import numpy as np
import pytest

from bikc_lite.data import list_episodes, read_episode, read_extra, write_episode, write_extra


def _arrays(t=12, seed=0):
    rng = np.random.default_rng(seed)
    return dict(qpos=rng.normal(size=(t, 14)), qvel=rng.normal(size=(t, 14)), action=rng.normal(size=(t, 14)))


def test_round_trip_with_everything(tmp_path):
    a = _arrays()
    rng = np.random.default_rng(1)
    imgs = {"top": rng.integers(0, 256, size=(12, 6, 8, 3), dtype=np.uint8)}
    poses, rewards = rng.normal(size=(12, 7)), np.arange(12) % 5
    p = write_episode(tmp_path / "episode_0.hdf5", **a, images=imgs, object_poses=poses, rewards=rewards,
                      seed=42, extra={"task": "transfer_cube", "success": True, "info": {"k": [1, 2]}})
    ep = read_episode(p)
    for k in ("qpos", "qvel", "action"):
        np.testing.assert_array_equal(getattr(ep, k), a[k])
    np.testing.assert_array_equal(ep.images["top"], imgs["top"])
    np.testing.assert_array_equal(ep.object_poses, poses)
    np.testing.assert_array_equal(ep.rewards, rewards)
    assert ep.seed == 42 and len(ep) == 12 and ep.path == p and ep.cameras == ("top",)
    assert ep.attrs["task"] == "transfer_cube" and ep.attrs["success"] is True and ep.attrs["info"] == {"k": [1, 2]}
    assert ep.attrs["mujoco_version"] == mujoco.__version__ and ep.attrs["sim"] is True
    assert read_episode(p, images=False).images == {}
    # the file is laid out as ACT's record_sim_episodes writes it
    with h5py.File(p) as f:
        assert f["/observations/qpos"].shape == (12, 14) and f["/action"].shape == (12, 14)
        assert f["/observations/images/top"].dtype == np.uint8 and bool(f.attrs["sim"])


def test_reads_act_layout_without_extras(tmp_path):
    """A file with only ACT's keys (as in ACT's released sim episodes) loads; extras are None."""
    p = tmp_path / "episode_3.hdf5"
    a = _arrays(t=7, seed=5)
    frames = np.full((7, 4, 6, 3), 9, np.uint8)
    with h5py.File(p, "w") as f:
        f.attrs["sim"] = True
        obs = f.create_group("observations")
        obs.create_dataset("qpos", data=a["qpos"].astype(np.float32))
        obs.create_dataset("qvel", data=a["qvel"].astype(np.float32))
        obs.create_group("images").create_dataset("top", data=frames, chunks=(1, 4, 6, 3))
        f.create_dataset("action", data=a["action"].astype(np.float32))
    ep = read_episode(p)
    np.testing.assert_allclose(ep.qpos, a["qpos"], rtol=1e-6)
    assert ep.object_poses is None and ep.rewards is None and ep.seed is None and ep.success is None
    np.testing.assert_array_equal(ep.images["top"], frames)


def test_errors_name_the_file_and_the_problem(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.hdf5"):
        read_episode(tmp_path / "nope.hdf5")
    p = write_episode(tmp_path / "episode_0.hdf5", **_arrays())
    # truncated file
    trunc = tmp_path / "episode_1.hdf5"
    trunc.write_bytes(p.read_bytes()[: os.path.getsize(p) // 3])
    with pytest.raises(ValueError, match=r"episode_1\.hdf5.*(truncated|cannot be read)"):
        read_episode(trunc)
    # missing key and bad shape
    bad = tmp_path / "episode_2.hdf5"
    with h5py.File(bad, "w") as f:
        f.create_dataset("observations/qpos", data=np.zeros((5, 14)))
        f.create_dataset("observations/qvel", data=np.zeros((5, 14)))
    with pytest.raises(ValueError, match=r"episode_2\.hdf5: missing dataset '/action'"):
        read_episode(bad)
    with h5py.File(bad, "a") as f:
        f.create_dataset("action", data=np.zeros((4, 14)))
    with pytest.raises(ValueError, match=r"'/action' has shape \(4, 14\), expected \(5, 14\)"):
        read_episode(bad)
    with pytest.raises(ValueError, match="no images for camera 'top'"):
        read_episode(p, images=["top"])
    # bad input to the writer
    with pytest.raises(ValueError, match=r"qpos must have shape \(T, 14\)"):
        write_episode(tmp_path / "x.hdf5", qpos=np.zeros((3, 13)), qvel=np.zeros((3, 14)), action=np.zeros((3, 14)))
    with pytest.raises(ValueError, match="same number"):
        write_episode(tmp_path / "x.hdf5", qpos=np.zeros((3, 14)), qvel=np.zeros((2, 14)), action=np.zeros((3, 14)))
    with pytest.raises(ValueError, match=r"images\['top'\] must be"):
        write_episode(tmp_path / "x.hdf5", **_arrays(), images={"top": np.zeros((12, 4, 4, 3))})
    assert not (tmp_path / "x.hdf5").exists()


def test_writes_refuse_overwrite_and_are_atomic(tmp_path):
    p = write_episode(tmp_path / "episode_0.hdf5", **_arrays(seed=1))
    before = p.read_bytes()
    with pytest.raises(FileExistsError):
        write_episode(p, **_arrays(seed=2))
    # a failure in the middle of writing (an attribute that cannot be stored) leaves the old file
    with pytest.raises(TypeError):
        write_episode(p, **_arrays(seed=2), extra={"bad": object()}, overwrite=True)
    assert p.read_bytes() == before
    assert sorted(x.name for x in tmp_path.iterdir()) == ["episode_0.hdf5"]  # no temporary left behind
    write_episode(p, **_arrays(seed=2), overwrite=True)
    np.testing.assert_array_equal(read_episode(p).qpos, _arrays(seed=2)["qpos"])


def test_extra_groups_add_replace_and_keep_the_rest(tmp_path):
    a = _arrays()
    p = write_episode(tmp_path / "episode_0.hdf5", **a, rewards=np.zeros(12, int))
    write_extra(p, "keyposes", {"index": np.array([0, 5, 11]), "left": np.array([0, 11])}, attrs={"method": "x"})
    got = read_extra(p, "keyposes")
    np.testing.assert_array_equal(got["index"], [0, 5, 11])
    write_extra(p, "keyposes", {"index": np.array([0, 11])})  # replace: the old keys go away
    assert set(read_extra(p, "keyposes")) == {"index"}
    ep = read_episode(p)
    for k in ("qpos", "qvel", "action"):
        np.testing.assert_array_equal(getattr(ep, k), a[k])
    with pytest.raises(ValueError, match="no extra group '/extra/other'"):
        read_extra(p, "other")
    with pytest.raises(ValueError, match="extra group name"):
        write_extra(p, "a/b", {"x": np.zeros(1)})
    with pytest.raises(FileNotFoundError):
        write_extra(tmp_path / "missing.hdf5", "k", {"x": np.zeros(1)})


def test_list_episodes_numeric_order_and_errors(tmp_path):
    for i in (10, 2, 0, 1):
        write_episode(tmp_path / f"episode_{i}.hdf5", **_arrays(t=2))
    (tmp_path / "episode_x.hdf5").write_text("not an episode")
    (tmp_path / "summary.json").write_text("{}")
    assert [p.name for p in list_episodes(tmp_path)] == [f"episode_{i}.hdf5" for i in (0, 1, 2, 10)]
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(FileNotFoundError, match="no episode_<i>.hdf5 files"):
        list_episodes(empty)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        list_episodes(tmp_path / "missing")


def test_ensure_demos_waits_for_another_process_filling_the_folder(tmp_path):
    """Two notebooks that need the same demos (run at once by `notebooks --jobs 2`) take turns:
    the second waits for the folder's lock, then reuses what the first wrote. Without the lock it
    would see a half-written folder (episodes, no summary yet) and refuse it."""
    import json
    import threading
    import time

    from bikc_lite.sim import demos as D
    from bikc_lite.utils import folder_lock

    out = tmp_path / "demos" / "transfer_cube"
    result = {}
    with folder_lock(out):  # "another process" is recording: one episode written, no summary yet
        out.mkdir(parents=True)
        (out / "episode_0.hdf5").write_bytes(b"recorded")

        def second():
            try:
                result["paths"] = D.ensure_demos("transfer_cube", 1, 0, out, progress=False)
            except Exception as exc:  # noqa: BLE001 - reported by the assertions below
                result["error"] = exc

        t = threading.Thread(target=second)
        t.start()
        time.sleep(1.0)
        assert t.is_alive() and not result, f"ensure_demos did not wait for the lock: {result}"
        summary = {**D._settings("transfer_cube", 0, None, (240, 320), 0.0), "episodes": 1}
        (out / "summary.json").write_text(json.dumps(summary))
    t.join(30)
    assert result.get("paths") == [out / "episode_0.hdf5"], result
    assert (out / "episode_0.hdf5").read_bytes() == b"recorded"  # reused, not re-recorded
