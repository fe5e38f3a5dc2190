"""Checkers of notebooks 04 and 05: each accepts the reference, rejects a broken version, falls back."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from bikc_lite import checks
from bikc_lite import consistency as cm
from bikc_lite.config import get_preset
from bikc_lite.nets import FiLM
from bikc_lite.policies import KeyposePredictor, build_networks, obs_spec
from checker_contract import assert_checker_contract


def memory_without_type_embeddings(model, obs, last):
    d = model.cfg.predictor_dim
    state = torch.cat([obs["qpos"], obs["object_poses"]], dim=-1)
    tok = model.obs_tokens(state).view(state.shape[0], -1, d)
    return torch.cat([tok, model.qpos_token(obs["qpos"]).unsqueeze(1),
                      model.keypose_token(last).unsqueeze(1)], dim=1)


def forward_without_carrying_the_query(model, obs, last):
    mem = model.memory(obs, last)
    q0 = model.query.expand(mem.shape[0], -1, -1)
    weights, q = [], q0
    for layer in model.layers:
        q, w = layer(q0, mem)  # every layer restarts from the raw query
        weights.append(w[:, 0])
    return model.head(q[:, 0]), torch.stack(weights, dim=1)


def loss_summed_over_dimensions(model, batch):
    return ((model(batch["obs"], batch["last_keypose"]) - batch["target_keypose"]) ** 2).sum(1).mean()


def bins_keypose_adding_the_offset_of_bin_zero(logits, offsets, centers, u=None):
    k = logits.argmax(1) if u is None else (logits.softmax(1).cumsum(1) <= u[:, None]).sum(1).clamp(max=logits.shape[1] - 1)
    return centers[k] + offsets[:, 0]


def film_one_plus_scale(x, cond, proj):
    scale, bias = proj(cond).unsqueeze(-1).chunk(2, dim=1)
    return (1 + scale) * x + bias


def ct_loss_with_steps_reversed(gen, batch, step, total, rng):
    cond = gen.condition(batch["obs"], batch["target_keypose"])
    return cm.ct_loss(gen.unet, batch["action"], cond, total - 1 - step, total, gen.preset.consistency, rng=rng)


def ct_loss_without_keypose(gen, batch, step, total, rng):
    return cm.ct_loss(gen.unet, batch["action"], gen.encoder(batch["obs"]), step, total,
                      gen.preset.consistency, rng=rng)


CASES = [
    (checks.check_memory_tokens, checks.reference_memory_tokens, memory_without_type_embeddings),
    (checks.check_predictor_forward, checks.reference_predictor_forward, forward_without_carrying_the_query),
    (checks.check_keypose_loss, checks.reference_keypose_loss, loss_summed_over_dimensions),
    (checks.check_bins_keypose, checks.reference_bins_keypose, bins_keypose_adding_the_offset_of_bin_zero),
    (checks.check_film, checks.reference_film, film_one_plus_scale),
    (checks.check_keypose_ct_loss, checks.reference_keypose_ct_loss, ct_loss_with_steps_reversed),
    (checks.check_keypose_ct_loss, checks.reference_keypose_ct_loss, ct_loss_without_keypose),  # crashes
]


@pytest.mark.parametrize("checker,reference,broken", CASES, ids=lambda f: getattr(f, "__name__", "?"))
def test_checker_pass_fail_unsolved(checker, reference, broken, capsys):
    assert_checker_contract(checker, reference, broken, capsys)


def _stub(*a, **k):
    raise NotImplementedError


P = get_preset("smoke")


def _predictor_inputs(b=3):
    torch.manual_seed(0)
    m = KeyposePredictor(obs_spec("transfer_cube", "state", P.policy), P.policy)
    return m, {"qpos": torch.randn(b, 14), "object_poses": torch.randn(b, 7)}, torch.randn(b, 14)


def test_fallbacks_keep_the_exercise_signature_and_return_reference_values():
    m, obs, last = _predictor_inputs()
    assert torch.equal(checks.check_memory_tokens(_stub)(m, obs, last), m.memory(obs, last))
    out, att = checks.check_predictor_forward(_stub)(m, obs, last)
    ref_out, ref_att = m(obs, last, return_attention=True)
    assert torch.equal(out, ref_out) and torch.equal(att, ref_att)
    f = FiLM(5, 3)
    x, c = torch.randn(2, 3, 4), torch.randn(2, 5)
    assert torch.allclose(checks.check_film(_stub)(x, c, f.proj), f(x, c))
    gen = build_networks("bikc", "transfer_cube", "state", P)[0]
    batch = {"obs": {"qpos": torch.randn(2, 2, 14), "object_poses": torch.randn(2, 2, 7)},
             "target_keypose": torch.randn(2, 14), "action": torch.rand(2, 16, 14) * 2 - 1}
    loss, info = checks.check_keypose_ct_loss(_stub)(gen, batch, 3, 10, torch.Generator().manual_seed(1))
    ref, ref_info = gen.loss(batch, 3, 10, rng=torch.Generator().manual_seed(1))
    assert torch.allclose(loss, ref) and info.n_points == ref_info["n_points"]


def test_the_loss_handed_back_keeps_gradients():
    m, obs, last = _predictor_inputs(4)
    batch = {"obs": obs, "last_keypose": last, "target_keypose": torch.zeros(4, 14)}
    for fn in (checks.check_keypose_loss(checks.reference_keypose_loss), checks.check_keypose_loss(_stub)):
        loss = fn(m, batch)
        assert loss.requires_grad
        assert torch.allclose(loss, F.mse_loss(m(obs, last), batch["target_keypose"]))


def test_reference_film_is_the_module():
    f = FiLM(4, 6)
    x, c = torch.randn(3, 6, 8), torch.randn(3, 4)
    assert torch.allclose(checks.reference_film(x, c, f.proj), f(x, c))


def test_a_passing_solution_is_the_one_handed_back(capsys):
    def mine(x, cond, proj):
        s, b = proj(cond)[:, :, None].chunk(2, dim=1)
        return x * s + b

    assert checks.check_film(mine).__wrapped__ is mine


def _pads_with_the_keypose_frame(keyposes, length, t, obs_horizon, horizon):
    # the official code's rule: past the stage end, repeat the action at the keypose step itself
    ref = checks.reference_traj_window(keyposes, length, t, obs_horizon, horizon)
    end_action = ref["action"].copy()
    end_action[ref["is_pad"].astype(bool)] = ref["target"]
    return {**ref, "action": end_action}


def _history_clipped_wrong(keyposes, length, t, obs_horizon, horizon):
    ref = checks.reference_traj_window(keyposes, length, t, obs_horizon, horizon)
    return {**ref, "obs": np.arange(t - obs_horizon + 1, t + 1)}          # negative indices at the start


@pytest.mark.parametrize("broken", [_pads_with_the_keypose_frame, _history_clipped_wrong])
def test_traj_window_checker(broken, capsys):
    assert_checker_contract(checks.check_traj_window, checks.reference_traj_window, broken, capsys)


def test_traj_window_reference_by_hand():
    w = checks.reference_traj_window(np.array([0, 167, 306, 399]), 400, 160, 2, 16)
    assert w["obs"].tolist() == [159, 160] and w["target"] == 167
    assert w["action"].tolist() == list(range(160, 167)) + [166] * 9          # padded with a_{t_{j+1} - 1}
    assert w["is_pad"].tolist() == [0] * 7 + [1] * 9
    last = checks.reference_traj_window(np.array([0, 167, 306, 399]), 400, 399, 2, 16)
    assert last["action"].tolist() == [399] * 16 and last["is_pad"].tolist() == [0] + [1] * 15


def test_hints_for_the_condition_the_rng_and_the_tokens(capsys):
    from bikc_lite.policies import KeyposePredictor  # noqa: F401  (the checker builds its own models)

    def no_keypose(generator, batch, step, total_steps, rng):       # the keypose left out of the condition
        return cm.ct_loss(generator.unet, batch["action"], generator.encoder(batch["obs"]), step, total_steps,
                          generator.objective.cfg, rng=rng)

    checks.check_keypose_ct_loss(no_keypose)
    assert "C_obs + C_k" in capsys.readouterr().out

    def no_rng(generator, batch, step, total_steps, rng):            # fresh randomness instead of the given rng
        cond = torch.cat([generator.encoder(batch["obs"]), generator.keypose_mlp(batch["target_keypose"])], dim=1)
        return cm.ct_loss(generator.unet, batch["action"], cond, step, total_steps, generator.objective.cfg)

    checks.check_keypose_ct_loss(no_rng)
    assert "rng=rng" in capsys.readouterr().out

    def no_type_embedding(model, obs, last_keypose):                 # the last-keypose token without its type embedding
        mem = checks.reference_memory_tokens(model, obs, last_keypose).clone()
        mem[:, -1] = mem[:, -1] - model.type_embedding.weight[2] if hasattr(model, "type_embedding") else mem[:, -1] + 1
        return mem

    checks.check_memory_tokens(no_type_embedding)
    out = capsys.readouterr().out
    assert "the last-keypose token differs" in out and "observation token" not in out.split("Hint:")[1].split("(")[0]
