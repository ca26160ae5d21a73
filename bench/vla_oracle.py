"""A diagnostic: the built-in VLA with the simulator's true key points in its head's context.

`bench/policy.py --oracle-points` runs episodes with this wrapper. A checkpoint with
`aux_in_context` (`vlaconf-policy add-context`) feeds the flow head its own key-point
estimate; here the auxiliary head's output is replaced, at every inference, by the true
points of `obs.sim_state` (normalised as the head's targets; a slot the task lacks keeps
the head's own value). The success rate it gives bounds what a better estimate alone could
buy: if it barely moves, the head does not act on its context and a better estimate will
not help. A robot has no such input: this never runs outside a bench.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from vla_trace import Wrapped  # bench/ is on sys.path wherever this module is imported

from vlaconf.policies.base import Observation, PolicyOutput
from vlaconf.policies.builtin_vla import BuiltinVLA
from vlaconf.policies.vla_checkpoint import VLACheckpoint
from vlaconf.sim.key_points import environment_state


class _TrueHead(nn.Module):
    """Stands in for the auxiliary head: the truth where set, the head's output elsewhere."""

    def __init__(self, head: nn.Module):
        super().__init__()
        self.head = head
        self.truth: Tensor | None = None

    def forward(self, xy: Tensor) -> Tensor:
        out: Tensor = self.head(xy)
        if self.truth is None:
            return out
        # environment_state holds MAX_POINTS points; the head may have fewer (aux_points).
        truth = self.truth[:, : out.shape[1]].to(out.dtype)
        return torch.where(torch.isnan(truth), out, truth)


def check(ckpt: VLACheckpoint, flag: str = "--oracle-points") -> None:
    """Raise ValueError naming what `ckpt` lacks for `flag`'s wrapper (touches nothing)."""
    if not ckpt.model.cfg.aux_in_context or ckpt.model.aux_head is None:
        raise ValueError(f"{flag} needs a checkpoint whose head takes its key points "
                         "(model.aux_in_context; see vlaconf-policy add-context)")
    if ckpt.norm.env_mean is None:
        raise ValueError(f"{flag} needs the checkpoint's key-point normaliser "
                         "(norm.env_mean), which this one lacks")


class OraclePoints(Wrapped):
    """`vla` acting on the true key points. Its model's auxiliary head is swapped in place,
    and the model is the checkpoint's own: give it a `BuiltinVLA` of a checkpoint used for
    nothing else."""

    def __init__(self, vla: BuiltinVLA):
        check(vla.ckpt)
        self.vla = vla
        self.true_head = _TrueHead(vla.model.aux_head)
        vla.model.aux_head = self.true_head

    def reset(self, *, instruction: str, seed: int) -> None:
        self.vla.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        env = self.vla.ckpt.norm.norm_env(environment_state(obs.sim_state))
        self.true_head.truth = torch.from_numpy(env)[None]
        return self.vla.infer(obs)


class PointsOnly(Wrapped):
    """`vla` whose flow head sees only its key-point context and the raw proprio: the learned
    features (pooled visual tokens, proprio token, keypoint projection) are zeroed at every
    inference, as `--context-dropout` zeroes them on a share of training samples. With
    `OraclePoints` inside it, it asks whether the head can grasp from the true points alone.
    Patches the model's `velocity` in place: give it a `BuiltinVLA` used for nothing else."""

    def __init__(self, vla: BuiltinVLA | OraclePoints):
        check(vla.ckpt, "--points-only")
        self.vla = vla  # type: ignore[assignment]  # an OraclePoints delegates the same way
        model = vla.model
        inner = model.velocity

        def velocity(x_t: Tensor, t: Tensor, context: Tensor) -> Tensor:
            return inner(x_t, t, model.drop_learned_context(context, 1.0))

        model.velocity = velocity  # type: ignore[method-assign]

    def reset(self, *, instruction: str, seed: int) -> None:
        self.vla.reset(instruction=instruction, seed=seed)

    def infer(self, obs: Observation) -> PolicyOutput:
        return self.vla.infer(obs)
