"""Presets, the environment switch, and documented fields."""

import ast
import dataclasses
import inspect
import re

import pytest

from bikc_lite import cli, config


def test_default_env_and_argument(monkeypatch):
    monkeypatch.delenv(config.PRESET_ENV, raising=False)
    assert config.get_preset().name == "lesson"
    monkeypatch.setenv(config.PRESET_ENV, "smoke")
    assert config.get_preset().name == "smoke"
    assert config.get_preset("paper").name == "paper"  # the argument wins


def test_unknown_preset_lists_valid(monkeypatch):
    monkeypatch.setenv(config.PRESET_ENV, "tiny")
    with pytest.raises(ValueError, match="smoke, lesson, reference, paper"):
        config.get_preset()


def test_presets_are_ordered_by_size():
    s, l, p = (config.get_preset(n) for n in ("smoke", "lesson", "paper"))
    assert s.toy.ct_steps < l.toy.ct_steps < p.toy.ct_steps
    assert s.consistency == p.consistency == config.ConsistencyConfig()  # the paper's CT settings
    # the lesson preset changes only the grid (N = 11 throughout, sigma_max 10), nothing else of CT
    assert dataclasses.replace(l.consistency, s0=10, s1=160, sigma_max=80.0) == p.consistency
    assert (l.consistency.s0, l.consistency.s1, l.consistency.sigma_max) == (10, 10, 10.0)


def _flat(d, prefix=""):
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def test_reference_is_the_lesson_trained_longer():
    # the documented recipe: every field of the lesson preset but the generator's step count
    lesson, ref = (_flat(config.get_preset(n).to_dict()) for n in ("lesson", "reference"))
    differ = {k for k in lesson if lesson[k] != ref[k]}
    assert differ == {"name", "train.generator_steps"}
    assert ref["train.generator_steps"] == 40000 and ref["eval.action_smoothing"] == 9


def test_every_config_field_has_a_docstring():
    from bikc_lite import config_sections

    checked = set()
    for module in (config, config_sections):
        for node in ast.parse(inspect.getsource(module)).body:
            if isinstance(node, ast.ClassDef):
                body = node.body
                for i, stmt in enumerate(body):
                    if isinstance(stmt, ast.AnnAssign):
                        nxt = body[i + 1] if i + 1 < len(body) else None
                        assert isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant), \
                            f"{node.name}.{stmt.target.id} has no docstring"
                        checked.add(node.name)
    # every section of a preset was among the classes read
    assert {type(getattr(config.get_preset("smoke"), f.name)).__name__
            for f in dataclasses.fields(config.Preset) if f.name != "name"} <= checked
    assert all(dataclasses.is_dataclass(c) for c in (config.Preset, config.ToyConfig))


def test_override_parses_to_the_field_types_and_leaves_the_rest():
    base = config.get_preset("lesson")
    p = cli.override(base, ["consistency.sigma_max=80", "consistency.s1=160", "policy.down_dims=64,128,256",
                               "eval.max_steps=120", "train.ema_power=0"])
    assert p.consistency.sigma_max == 80.0 and isinstance(p.consistency.sigma_max, float)
    assert p.consistency.s1 == 160 and p.policy.down_dims == (64, 128, 256)
    assert p.eval.max_steps == 120 and p.train.ema_power == 0.0 and isinstance(p.train.ema_power, float)
    q = cli.override(config.get_preset("smoke"), ["eval.max_steps=None", "diffusion.clip_sample=false",
                                                     "policy.image_size=96x128", "diffusion.beta_schedule= linear "])
    assert q.eval.max_steps is None and q.diffusion.clip_sample is False
    assert q.policy.image_size == (96, 128) and q.diffusion.beta_schedule == "linear"
    # everything not named is unchanged, and the base preset is not mutated
    assert dataclasses.replace(p.consistency, sigma_max=base.consistency.sigma_max, s1=base.consistency.s1) == base.consistency
    assert p.diffusion == base.diffusion and p.train.lr == base.train.lr and base.consistency.s1 == 10
    # the stored dict round-trips
    assert config.preset_from_dict(p.to_dict()) == p
    assert cli.override(base, []) == base


@pytest.mark.parametrize("item, needle", [
    ("sigma_max=80", "expected section.field=value"),
    ("consistency.sigma_max", "expected section.field=value"),
    ("model.depth=3", "unknown section 'model' here; valid: consistency, diffusion"),
    ("consistency.sigmamax=3", "consistency has no field 'sigmamax'; valid: sigma_min, sigma_max"),
    ("train.batch_size=big", "cannot read 'big' as int"),
    ("train.batch_size=1.5", "cannot read '1.5' as int"),
    ("policy.image_size=96", "cannot read '96' as tuple[int, int]"),
    ("policy.down_dims=64,,128", "cannot read '64,,128' as tuple[int, ...]"),
    ("consistency.sigma_max=inf", "floats must be finite"),
    ("diffusion.clip_sample=maybe", "cannot read 'maybe' as bool"),
])
def test_override_refuses_bad_assignments_by_name(item, needle):
    with pytest.raises(ValueError, match=re.escape(needle)):
        cli.override(config.get_preset("lesson"), [item])


def test_train_sections_exclude_what_training_ignores():
    with pytest.raises(ValueError, match="unknown section 'eval' here; valid: consistency, diffusion, policy, train"):
        cli.override(config.get_preset("lesson"), ["eval.episodes=3"], config.TRAINING_SECTIONS)


def test_presets_stored_by_earlier_versions_still_load():
    """A checkpoint written before epsilon moved to the eval section (and DDIM steps to diffusion) loads,
    and keeps its own values."""
    d = config.get_preset("lesson").to_dict()
    d["eval"].pop("keypose_threshold")
    d["policy"].update(keypose_threshold=0.3, ddim_steps=7)
    p = config.preset_from_dict(d)
    assert p.eval.keypose_threshold == 0.3 and p.diffusion.eval_steps == 7
    assert not hasattr(p.policy, "keypose_threshold") and not hasattr(p.policy, "ddim_steps")
    with pytest.raises(TypeError, match="no field.*depth"):
        config.preset_from_dict({**d, "policy": {**d["policy"], "depth": 3}})


def test_toys_and_policies_own_their_consistency_settings():
    lesson = config.get_preset("lesson")
    # the policies' lesson grid is coarse; the toys keep the paper's curriculum 10 -> 160 up to 80
    assert (lesson.consistency.s1, lesson.consistency.sigma_max) == (10, 10.0)
    assert (lesson.toy.consistency.s0, lesson.toy.consistency.s1, lesson.toy.consistency.sigma_max) == (10, 160, 80.0)
    changed = cli.override(lesson, ["consistency.sigma_max=5"])
    assert changed.toy.consistency == lesson.toy.consistency
    assert config.preset_from_dict(changed.to_dict()) == changed  # the nested toy section round-trips


def test_one_parser_for_keyposes_set():
    from bikc_lite.keyposes import KeyposeConfig

    cfg = cli.override_fields(KeyposeConfig.for_task("insertion"),
                              ["stall=off", "stall_arms=left,right", "merge_gap=10", "contact_arms=right"])
    assert (cfg.stall, cfg.stall_arms, cfg.merge_gap, cfg.contact_arms) == (False, ("left", "right"), 10, ("right",))
    for item, needle in (("merge_gap=ten", "cannot read 'ten' as int"), ("stall=perhaps", "as bool"),
                         ("nope=1", "KeyposeConfig has no field 'nope'"), ("merge_gap", "expected field=value")):
        with pytest.raises(ValueError, match=re.escape(needle)):
            cli.override_fields(KeyposeConfig(), [item])
    with pytest.raises(ValueError, match="unknown arm"):
        cli.override_fields(KeyposeConfig(), ["stall_arms=middle"])


def test_a_checkpoint_from_before_the_act_section_still_matches_its_preset():
    # presets stored before ACT existed have no "act": they take their preset's, so the lesson
    # checkpoints of earlier versions are still recognised as lesson checkpoints
    d = config.get_preset("lesson").to_dict()
    del d["act"]
    old = config.preset_from_dict(d)
    assert old == config.get_preset("lesson")
    assert old.act != config.ACTConfig()  # the lesson's CPU sizes, not the class defaults


@pytest.mark.parametrize("assignment, needle", [
    ("train.batch_size=0", "train.batch_size must be >= 1, got 0"),
    ("train.checkpoint_every=0", "train.checkpoint_every must be >= 1"),
    ("train.val_every=0", "train.val_every must be >= 1"),
    ("train.lr=-1", "train.lr must be > 0"),
    ("policy.action_horizon=17", "policy.action_horizon must be between 1 and the chunk's horizon (16)"),
    ("consistency.sigma_min=20", "consistency.sigma_min must be > 0 and below sigma_max"),
    ("consistency.training=ict", "consistency.training must be 'ct', 'ect' or 'cd'"),
    ("consistency.training=cd", "consistency.teacher must be a diffusion policy's checkpoint folder with training='cd'"),
    ("consistency.teacher=runs/dp", "consistency.teacher must be a diffusion policy's checkpoint folder with training='cd' "
                                    "(and only then), got 'runs/dp'"),
    ("consistency.ect_top_fraction=1.5", "consistency.ect_top_fraction must be in [0, 1]"),
    ("consistency.denoise_decay=0.5", "consistency.denoise_decay must be None, or in (0, 1] together with "
                                      "denoise_weight > 0"),
])
def test_set_values_are_range_checked_where_the_field_is_defined(assignment, needle):
    """Reliability review (bde19e7), low: `--set train.batch_size=0`, `checkpoint_every=0` or an action
    horizon longer than the chunk were accepted and failed later (or looped)."""
    from bikc_lite.cli import override

    with pytest.raises(ValueError, match=re.escape(needle)):
        override(config.get_preset("reference"), [assignment])
    for name in ("smoke", "lesson", "reference", "paper"):  # every preset itself is in range
        config.get_preset(name)


def test_set_applies_the_assignments_of_a_section_together_in_any_order():
    """consistency.training=cd is valid only with a teacher: the two may be given in either order."""
    from bikc_lite.cli import override

    for items in (["consistency.training=cd", "consistency.teacher=runs/dp"],
                  ["consistency.teacher=runs/dp", "consistency.training=cd"]):
        c = override(config.get_preset("reference"), items).consistency
        assert (c.training, c.teacher) == ("cd", "runs/dp")
    later = override(config.get_preset("reference"), ["train.lr=0.1", "train.lr=0.2"])
    assert later.train.lr == 0.2  # the later assignment of a field wins


def test_a_faded_denoising_term_is_set_and_survives_the_checkpoints_dict():
    from bikc_lite.cli import override

    p = override(config.get_preset("reference"), ["consistency.denoise_weight=1", "consistency.denoise_decay=0.5"])
    assert (p.consistency.denoise_weight, p.consistency.denoise_decay) == (1.0, 0.5)
    back = config.preset_from_dict(p.to_dict())
    assert back == p and back.consistency.denoise_decay == 0.5
