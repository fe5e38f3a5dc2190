"""The teacher of consistency distillation (``consistency.training='cd'``): a trained diffusion policy,
frozen, whose DDIM steps give the consistency targets (:func:`bikc_lite.consistency.cd_loss`)."""

from __future__ import annotations

from pathlib import Path

import torch

from .objectives import DiffusionObjective


class DiffusionTeacher:
    """A trained diffusion generator (a :class:`~bikc_lite.policies.generator.TrajectoryGenerator` with a
    :class:`DiffusionObjective`) frozen as the teacher of consistency distillation.

    Copies of the student (its EMA) share it rather than copy it, and it is never saved with the
    student: only the student's weights are the policy.
    """

    def __init__(self, generator):
        if not isinstance(getattr(generator, "objective", None), DiffusionObjective):
            raise ValueError("a consistency-distillation teacher must be a diffusion generator (policy dp or kdp), "
                             f"got one trained with {getattr(generator.objective, 'name', generator.objective)!r}")
        self.generator = generator.eval()
        for p in generator.parameters():
            p.requires_grad_(False)
        self.ddpm = generator.objective.ddpm

    def __deepcopy__(self, memo):
        return self

    @torch.no_grad()
    def condition(self, obs: dict, target_keypose: torch.Tensor | None = None) -> torch.Tensor:
        """The teacher's own global condition for a batch (its encoder [and keypose embedding])."""
        return self.generator.condition(obs, target_keypose if self.generator.uses_keypose else None)

    def denoiser(self, cond):
        """D(x, sigma) of the teacher for this batch's condition (:meth:`bikc_lite.diffusion.DDPM.denoiser`)."""
        return self.ddpm.denoiser(self.generator.unet, cond)


def attach_teacher(policy, preset, normalizer, device) -> dict | None:
    """With consistency.training='cd', load ``consistency.teacher`` and hand it to the generator's objective;
    the teacher must be a diffusion policy of the same task, observations, horizon, keypose input and
    normalizer (the same demos). Returns what the report records of it (folder, kind, weights sha256)."""
    objective = getattr(policy.generator, "objective", None)  # ACT's model has none
    if getattr(objective, "cfg", None) is None or getattr(objective.cfg, "training", None) != "cd":
        return None
    from ..utils import file_digests
    from .policy import load_policy

    folder = Path(preset.consistency.teacher)
    if not (folder / "policy.pt").exists():
        raise FileNotFoundError(f"consistency.teacher {folder} holds no trained policy (policy.pt); train one with "
                                f"`train --policy {'kdp' if policy.predictor is not None else 'dp'}` on the same demos")
    teacher = load_policy(folder, task=policy.task, obs_mode=policy.obs_mode, device=device)
    want = "kdp" if policy.generator.uses_keypose else "dp"
    problems = []
    if teacher.generator.uses_keypose != policy.generator.uses_keypose:
        problems.append(f"its generator {'is' if teacher.generator.uses_keypose else 'is not'} keypose-conditioned "
                        f"and the student's {'is' if policy.generator.uses_keypose else 'is not'} (use a {want} teacher)")
    if teacher.generator.horizon != policy.generator.horizon:
        problems.append(f"its chunks have {teacher.generator.horizon} actions, the student's {policy.generator.horizon}")
    if not teacher.normalizer.same_as(normalizer):
        problems.append("its normalizer differs from the one of these demos (train the teacher on the same demos)")
    if problems:
        raise ValueError(f"consistency.teacher {folder} cannot teach this {policy.kind} policy: " + "; ".join(problems))
    objective.teacher = DiffusionTeacher(teacher.generator)
    return {"folder": str(folder), "policy": teacher.kind, **file_digests([folder / "policy.pt"])}
