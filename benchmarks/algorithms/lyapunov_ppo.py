"""PPO that keeps the fused policy's Lyapunov function decreasing at the env's control period.

RMPfusion's Lyapunov function ``V`` decreases along the continuous-time closed loop whatever the
learned weights are (``dV/dt = -qdot^T B qdot``), but the envs apply the action as a zero-order hold
over ``dt``, and a policy that moves faster (what PPO with a time cost finds) can make ``V`` rise
within one held step. The benchmark's check of a rollout (:func:`benchmarks.protocol.evaluate.lyapunov_stats`)
allows a rise per step of ``rtol * |V0|``; fine-tuned policies exceeded it on a few test rollouts
(``python -m tools.studies.lyapunov_zoh``: the rise shrinks with ``dt^2``, so it is hold error, not
instability of the fused policy).

:class:`LyapunovPPO` adds a *projection* after every PPO update. It remembers the states of the
last ``memory`` updates: those its ``lyapunov_states`` source returns for the updated actor (the
benchmark: the actor's own deterministic rollouts on a few training tasks), or the rollout
buffer's. On them it predicts, with the envs' exact double-integrator step
``q' = q + dt qd + dt^2/2 a``, ``qd' = qd + dt a`` (``a`` = the policy's deterministic action,
clipped to the action box as the rollouts clip it), the one-step change of ``V`` relative to
``|V_ref|``, ``V`` at the start of the state's episode (for a buffer state whose episode began
before the buffer, its first state there: a smaller ``|V|``, a stricter bound). While some state
exceeds ``margin * rtol`` (the rollout check's allowance tightened by ``margin``), it takes
``inner_steps`` Adam steps on the actor's parameters minimising

    mean_i relu((V(s_i') - V(s_i)) / |V_ref,i| - margin * rtol)

over the violating states, then re-checks all states; at most ``max_steps`` steps per update.
Both ``V(s)`` and ``V(s')`` depend on the parameters; the gradient flows through both, through the
action and through the learned weights of the tree. The critic, the log-std and PPO's optimizer are
untouched; the next rollout is collected with the projected actor. A policy that satisfies the
bound on every remembered state is left exactly as it is; if the projection cannot satisfy it
within ``max_steps``, the PPO update is rejected (the actor before it restored, this update's
states forgotten).

The projection also keeps the actor's action inside the action box on the remembered states (a
second hinge, ``relu`` of the distance outside the box relative to its width): a clipped action is
not the fused policy's, and on the Franka the evaluations with clipped steps were where ``V`` rose
in one step by up to 2,936 ``|V0|`` against an allowance of 0.05 ``|V0|`` (a barrier's deceleration
cut off).

Why not the buffer's states alone: they are the *stochastic* policy's, and exploration noise
reaches states (fast, next to a cylinder or a joint limit) from which no action keeps a barrier's
potential from jumping within one held step; on the Franka 2-5 % of them violated the bound by
factors up to 10^6 after every update and the projection saturated without helping the
deterministic policy, which never visits them.

Works for actors that are :class:`~policies.rmp_policy.RMPPolicy` (an RMP-tree* whose adapter
passes ``obs["q"], obs["qd"]`` through as ``q, qd``) on acceleration-controlled envs with a
``dt`` (all envs of this package).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

try:
    from stable_baselines3 import PPO
except ImportError as err:  # pragma: no cover - exercised only without the extra
    raise ImportError(
        "benchmarks.algorithms.lyapunov_ppo needs stable-baselines3, which is not installed; "
        'install the extra with: pip install "rmp-envs[sb3]"'
    ) from err

StateSource = Callable[[Any], tuple[Mapping[str, Any], Any]]
"""``actor -> (obs, ref)``: the states a :class:`LyapunovPPO` update constrains."""

__all__ = [
    "LyapunovPPO",
    "LyapunovProjection",
    "StateSource",
    "box_excess",
    "buffer_reference_index",
    "one_step_change",
]


@dataclass(frozen=True)
class LyapunovProjection:
    """Settings of the projection step of :class:`LyapunovPPO`.

    Attributes:
        dt: Control period of the env (s): the hold time of one action.
        rtol: The rollout check's allowed rise per step relative to ``|V0|``
            (``EvalProtocol.lyapunov_rtol``).
        margin: The projection bounds the predicted rise by ``margin * rtol * |V_ref|``
            (``0 < margin <= 1``; below 1 leaves room for the states the buffer did not visit).
        max_steps: Most gradient steps per PPO update (0: only measure).
        inner_steps: Gradient steps on the violating states between two checks of all states.
        memory: The projection covers the states of this many last PPO updates (the violations
            are rare events: one update's buffer holds few of them).
        learning_rate: Adam learning rate of the projection (its own optimizer).
    """

    dt: float
    rtol: float
    margin: float = 0.5
    max_steps: int = 100
    inner_steps: int = 10
    memory: int = 10
    learning_rate: float = 1e-2

    def __post_init__(self) -> None:
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise ValueError(
                f"LyapunovProjection: dt must be a positive number of seconds, got {self.dt!r}"
            )
        if not (self.rtol > 0 and np.isfinite(self.rtol)):
            raise ValueError(f"LyapunovProjection: rtol must be positive, got {self.rtol!r}")
        if not (0 < self.margin <= 1):
            raise ValueError(f"LyapunovProjection: margin must be in (0, 1], got {self.margin!r}")
        if not (isinstance(self.max_steps, int) and self.max_steps >= 0):
            raise ValueError(
                f"LyapunovProjection: max_steps must be an int >= 0, got {self.max_steps!r}"
            )
        for name in ("inner_steps", "memory"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ValueError(f"LyapunovProjection: {name} must be an int >= 1, got {v!r}")
        if not (self.learning_rate > 0 and np.isfinite(self.learning_rate)):
            raise ValueError(
                f"LyapunovProjection: learning_rate must be positive, got {self.learning_rate!r}"
            )

    @property
    def bound(self) -> float:
        """The projection's bound on the predicted rise per step, relative to ``|V_ref|``."""
        return self.margin * self.rtol


def buffer_reference_index(episode_starts: np.ndarray) -> np.ndarray:
    """Per buffer state, the row of its episode's first state in the buffer.

    Args:
        episode_starts: ``(T, E)`` SB3's rollout-buffer flags (1 where an episode starts).

    Returns:
        ``(T, E)`` int64: the latest ``t' <= t`` with ``episode_starts[t', e]``, else 0.
    """
    starts = np.asarray(episode_starts) > 0.5
    T = starts.shape[0]
    rows = np.where(starts, np.arange(T)[:, None], 0)
    return np.maximum.accumulate(rows, axis=0).astype(np.int64)


def one_step_change(
    policy, obs: dict[str, torch.Tensor], low, high, dt: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Predicted one-step change of ``V`` under the policy's held action, ``V`` and the action.

    ``s'`` is the exact double-integrator step ``q' = q + dt qd + dt^2/2 a``, ``qd' = qd + dt a``
    of the policy's action ``a`` clipped to ``[low, high]`` (what the envs and the rollout engine
    apply). Differentiable in the policy's parameters.

    Args:
        policy: An :class:`~policies.rmp_policy.RMPPolicy`.
        obs: Batched observation tensors ``(N, ...)`` in the policy's dtype.
        low, high: ``(n,)`` action bounds (tensors in the policy's dtype).
        dt: Hold time (s).

    Returns:
        ``(V(s') - V(s), V(s), a)``: ``(N,)``, ``(N,)`` and the unclipped action ``(N, n)``.
    """
    q, qd, aux = policy.adapter(obs)
    out = policy.tree(q, qd, aux, metrics=False)
    dt = float(dt)
    a = torch.clamp(out.qdd, low, high)
    q1 = q + dt * qd + (0.5 * dt**2) * a
    qd1 = qd + dt * a
    V1 = policy.tree(q1, qd1, aux, metrics=False).V
    return V1 - out.V, out.V, out.qdd


def box_excess(a: torch.Tensor, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
    """How far an action ``(N, n)`` lies outside ``[low, high]``, per state ``(N,)``: the largest
    per-joint distance outside the box relative to its width (negative inside)."""
    width = high - low
    return torch.maximum((a - high) / width, (low - a) / width).amax(-1)


def _violating(excess: torch.Tensor, box: torch.Tensor) -> torch.Tensor:
    """States over the V bound or with the action outside the box, ``(N,)`` bool."""
    return (excess > 0) | (box > 0)


class LyapunovPPO(PPO):
    """SB3 PPO with the Lyapunov projection after every update (module docstring).

    Args:
        *args, **kwargs: :class:`stable_baselines3.PPO`'s.
        lyapunov: The projection's settings; ``None``: plain PPO.
        lyapunov_states: Where the states of each update come from: called with the actor
            (after PPO's epochs) it returns ``(obs, ref)``, batched observation tensors ``(N, ...)``
            and the index ``(N,)`` of each state's reference state (its episode's first). ``None``:
            the rollout buffer's states (the stochastic policy's; they include states only the
            exploration noise reaches, where no action keeps ``V`` from rising: the benchmark
            passes deterministic rollouts of the actor on training tasks instead).

    If the projection leaves states over the bound (``max_steps`` reached), the PPO update is
    rejected: the actor's parameters before it are restored and this update's states forgotten
    (they are the rejected actor's), so the actor always satisfies the bound on the states of its
    own last accepted rollouts.

    The statistics of every update are recorded in SB3's logger under ``lyapunov/``: ``states``
    (remembered), ``violations_before`` / ``violations_after`` (share of them over the bound),
    ``max_excess_before`` / ``max_excess_after`` (largest predicted rise over the bound,
    relative to ``|V_ref|``), ``box_violations_before`` (share of states whose action lies
    outside the action box), ``projection_steps`` and ``rejected`` (1 if the update was;
    ``violations_after`` is then the rejected candidate's).
    """

    def __init__(
        self,
        *args: Any,
        lyapunov: LyapunovProjection | None = None,
        lyapunov_states: StateSource | None = None,
        **kwargs: Any,
    ):
        self.lyapunov = lyapunov
        self.lyapunov_states = lyapunov_states
        self._projection_optimizer = None
        self._memory: list = []
        super().__init__(*args, **kwargs)

    def _excluded_save_params(self) -> list[str]:
        return [
            *super()._excluded_save_params(),
            "_projection_optimizer",
            "_memory",
            "lyapunov_states",
        ]

    def train(self) -> None:
        if self.lyapunov is None:
            super().train()
            return
        params = self._actor_parameters()
        before = [p.detach().clone() for p in params]
        super().train()
        stats = self.project()
        stats["rejected"] = 0.0
        if stats["violations_after"] > 0:  # reject: the actor before the update, its own states
            with torch.no_grad():
                for p, b in zip(params, before, strict=True):
                    p.copy_(b)
            self._memory.pop()
            stats["rejected"] = 1.0
        for k, v in stats.items():
            self.logger.record(f"lyapunov/{k}", v)

    def _actor_parameters(self) -> list[torch.nn.Parameter]:
        from policies.rmp_policy import RMPPolicy

        base = getattr(self.policy, "base", None)
        if not isinstance(base, RMPPolicy):
            raise TypeError(
                "LyapunovPPO's projection needs an RMPActorCriticPolicy around an RMPPolicy "
                f"(a policy with a Lyapunov function), got {type(base).__name__}; "
                "pass lyapunov=None for other policies"
            )
        return [p for p in base.parameters() if p.requires_grad]

    def project(self) -> dict[str, float]:
        """Adds this update's states to the memory and projects the actor on all remembered
        states; returns the statistics."""
        params = self._actor_parameters()
        base = self.policy.base
        lp = self.lyapunov
        self._remember(base)
        obs, ref = self._remembered(base)
        low = torch.as_tensor(self.action_space.low, dtype=base.dtype).reshape(-1)
        high = torch.as_tensor(self.action_space.high, dtype=base.dtype).reshape(-1)

        def check() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
            with torch.no_grad():
                dV, V, a = one_step_change(base, obs, low, high, lp.dt)
            V_ref = V[ref].abs().clamp_min(1e-12)
            excess, box = dV / V_ref - lp.bound, box_excess(a, low, high)
            bad = ~(torch.isfinite(excess) & torch.isfinite(box))
            if bool(bad.any()):
                raise FloatingPointError(
                    "LyapunovPPO: the predicted one-step change of V is not finite on "
                    f"{int(bad.sum())} of {excess.numel()} states; the policy produced NaN/inf"
                )
            return excess, box, V_ref

        if self._projection_optimizer is None:
            self._projection_optimizer = torch.optim.Adam(params, lr=lp.learning_rate)
        opt = self._projection_optimizer
        excess, box, V_ref = check()
        stats = {
            "states": float(excess.numel()),
            "violations_before": float(_violating(excess, box).float().mean()),
            "box_violations_before": float((box > 0).float().mean()),
            "max_excess_before": float(excess.max()),
        }
        steps = 0
        while steps < lp.max_steps and bool(_violating(excess, box).any()):
            sel = _violating(excess, box)  # steps on the violating states, then a full re-check
            sub = {k: v[sel] for k, v in obs.items()}
            sub_ref = V_ref[sel]
            for _ in range(min(lp.inner_steps, lp.max_steps - steps)):
                dV, _, a = one_step_change(base, sub, low, high, lp.dt)
                e, b = dV / sub_ref - lp.bound, box_excess(a, low, high)
                if not bool(_violating(e, b).any()):
                    break
                opt.zero_grad(set_to_none=True)
                (torch.relu(e).mean() + torch.relu(b).mean()).backward()
                opt.step()
                steps += 1
            excess, box, V_ref = check()
        stats.update(
            violations_after=float(_violating(excess, box).float().mean()),
            max_excess_after=float(excess.max()),
            projection_steps=float(steps),
        )
        return stats

    def _remember(self, base) -> None:
        """Adds this update's states (and each one's reference state) to the memory of the last
        ``memory`` updates: ``lyapunov_states(actor)``, or the rollout buffer's."""
        if self.lyapunov_states is not None:
            obs, ref = self.lyapunov_states(base)
            obs = {k: torch.as_tensor(obs[k], dtype=base.dtype) for k in base.obs_keys}
            ref = torch.as_tensor(ref, dtype=torch.int64)
            n = len(ref)
            if ref.shape != (n,) or any(v.shape[0] != n for v in obs.values()):
                raise ValueError(
                    "LyapunovPPO: lyapunov_states must return (obs, ref) with one row per state, got "
                    f"ref {tuple(ref.shape)} and obs { ({k: tuple(v.shape) for k, v in obs.items()}) }"
                )
            if n and not bool(((ref >= 0) & (ref < n)).all()):
                raise ValueError(
                    f"LyapunovPPO: lyapunov_states returned ref indices outside [0, {n})"
                )
            self._push((obs, ref))
            return
        buf = self.rollout_buffer
        T, E = buf.episode_starts.shape
        rows = buffer_reference_index(buf.episode_starts)  # (T, E)
        if buf.generator_ready:  # after PPO's epochs SB3 has flattened the buffer env-major
            ref = (rows.T + (np.arange(E) * T)[:, None]).reshape(-1)
        else:
            ref = (rows * E + np.arange(E)[None, :]).reshape(-1)
        obs = {}
        for k in base.obs_keys:
            arr = np.asarray(buf.observations[k])
            shape = arr.shape[(1 if buf.generator_ready else 2) :]
            obs[k] = torch.as_tensor(arr.reshape(T * E, *shape), dtype=base.dtype)
        self._push((obs, torch.as_tensor(ref)))

    def _push(self, entry) -> None:
        # one more than the window: a rejected update pops its entry and the window stays whole
        self._memory = [*self._memory, entry][-(self.lyapunov.memory + 1) :]

    def _remembered(self, base) -> tuple[dict[str, torch.Tensor], torch.Tensor]:
        """All remembered states ``(N, ...)`` and the index of each one's reference state."""
        window = self._memory[-self.lyapunov.memory :]
        if not window:
            raise RuntimeError("LyapunovPPO: no states remembered yet (collect a rollout first)")
        offsets = np.cumsum([0] + [len(r) for _, r in window])
        return (
            {k: torch.cat([o[k] for o, _ in window]) for k in base.obs_keys},
            torch.cat([r + int(off) for (_, r), off in zip(window, offsets, strict=False)]),
        )
