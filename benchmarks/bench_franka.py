"""Speed of the Franka task: ``python -m benchmarks.bench_franka``.

Prints, one torch thread (``--threads``), float32, the median of ``--repeats`` timed repeats:

* the FrankaObstacle expert at batch 10,000 (states/s), eager and compiled
  (:meth:`policies.rmp_policy.RMPPolicy.compile`), with the compile time. Eager is the default
  path, the lean path of :mod:`policies.tracing` (the eager aten ops replayed from a recording,
  bitwise the same results); the batch, predict, BC-step and LyapunovPPO figures are also printed
  with it off (``set_tracing(False)``: plain eager) and the ratio;
* one ``predict`` (a single observation, numpy in, numpy out), eager and compiled;
* one rmpfusion behaviour-cloning step at batch 200 as :class:`benchmarks.train.Fitter` trains
  (200 rows drawn from 2,000 states, evaluated through ``dataset_act``, Adam on one flat parameter
  buffer, :class:`benchmarks.train.BCOptimizer`; forward, MSE, backward, step), timed in turns
  without ``dataset_act``, with the lean path off and with the per-parameter optimizer;
* PPO fine-tuning of rmpfusion in the env loop (env steps/s of SB3's ``PPO.learn`` with
  :class:`policies.sb3.RMPActorCriticPolicy`, the fine-tuning defaults of
  :class:`benchmarks.finetune.FinetuneConfig`, rollouts and updates included);
* a HAND-WRITTEN REFERENCE timed in the same process: :func:`reference_tree`, a plain fused torch
  RMPflow tree of the same work (serial-chain FK of the 25 points with Jacobians and curvature by
  velocity propagation, 24 finite-cylinder barriers, goal attractor, 14 joint-limit barriers,
  damper, identity metric, Cholesky solve; no weights), eager and compiled, and the ratio of the
  expert to it;
* optionally (``--pinocchio``, needs the ``pin`` package) the one-state kinematics (frame
  positions, Jacobians and classical accelerations of the 25 points) by Pinocchio against
  :func:`policies.panda.panda_points`;
* env steps/s of ``FrankaObstacleEnv`` under random actions and lockstep expert rollouts (skip
  them with ``--skip-env`` / ``--skip-rollout``).

Timings on a shared machine are noisy: compare the ratios printed from one process.
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from policies.franka import EXPERT_LEAVES, cylinder_distance

ENV_ID = "rmp_envs/FrankaObstacle-v0"


def _median_time(fn: Callable[[], object], repeats: int, inner: int = 1) -> float:
    """Median wall time (s) of ``fn`` over ``repeats`` timed runs of ``inner`` calls each."""
    fn()  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(inner):
            fn()
        times.append((time.perf_counter() - t0) / inner)
    return statistics.median(times)


# --------------------------------------------------------------------------------------------------
# The hand-written reference tree
# --------------------------------------------------------------------------------------------------


def _cross(a: Tensor, b: Tensor) -> Tensor:
    """Explicit cross product over the last axis (broadcasting; no ``linalg.cross``)."""
    ax, ay, az = a.unbind(-1)
    bx, by, bz = b.unbind(-1)
    return torch.stack((ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx), -1)


#: The reference tree's leaf parameters (the expert's of issue 9's measurement; fixed here so that
#: the reference stays the same work when the expert is retuned).
REFERENCE_LEAVES: dict[str, dict[str, float]] = EXPERT_LEAVES


class _RefConstants:
    def __init__(self, dtype: torch.dtype):
        from policies import panda

        rot = torch.tensor(
            [panda._quat_to_mat(qq) for qq in panda.BODY_QUAT], dtype=torch.float64
        )  # (8, 3, 3)
        self.R0 = rot[0].to(dtype)
        self.F = rot[1:].to(dtype)
        self.t = torch.tensor(panda.BODY_POS, dtype=dtype)
        self.links = panda.POINT_LINKS
        offs = torch.tensor((panda.EE_OFFSET, *panda.CONTROL_POINT_OFFSETS), dtype=dtype)
        # points grouped by link: (link, point indices, offsets (n, 3))
        self.by_link = []
        for link in range(1, 8):
            idx = [k for k, lk in enumerate(panda.POINT_LINKS) if lk == link]
            self.by_link.append((link, idx, offs[idx]))
        order = [k for _, idx, _ in self.by_link for k in idx]
        self.inverse = torch.argsort(torch.tensor(order))
        self.radii = torch.tensor(panda.CONTROL_POINT_RADII, dtype=dtype)
        self.upper = torch.tensor(panda.JOINT_UPPER, dtype=dtype)
        self.lower = torch.tensor(panda.JOINT_LOWER, dtype=dtype)
        self.p = REFERENCE_LEAVES
        amax = panda.ACCELERATION_LIMITS
        self.vlim = torch.tensor(panda.VELOCITY_LIMITS, dtype=dtype)
        self.metric0 = torch.tensor(
            [self.p["damper"]["metric"] * min(amax) / a for a in amax], dtype=dtype
        )


def _ref_kinematics(q: Tensor, qd: Tensor, C: _RefConstants):
    """Serial-chain FK of the 25 points by velocity propagation: ``x, J, Jdot qd``."""
    B = q.shape[0]
    cq, sq = torch.cos(q), torch.sin(q)
    zero = q.new_zeros(B)
    one = q.new_ones(B)
    R = C.R0.expand(B, 3, 3)
    o = C.t[0].expand(B, 3)
    w = q.new_zeros(B, 3)
    al = q.new_zeros(B, 3)
    a = q.new_zeros(B, 3)
    zs, os_, frames = [], [], []
    for i in range(7):
        delta = R @ C.t[i + 1]
        a = a + _cross(al, delta) + _cross(w, _cross(w, delta))
        o = o + delta
        rz = torch.stack(
            (
                torch.stack((cq[:, i], -sq[:, i], zero), -1),
                torch.stack((sq[:, i], cq[:, i], zero), -1),
                torch.stack((zero, zero, one), -1),
            ),
            -2,
        )
        R = R @ C.F[i] @ rz
        z = R[:, :, 2]
        u = z * qd[:, i : i + 1]
        al = al + _cross(w, u)
        w = w + u
        zs.append(z)
        os_.append(o)
        frames.append((R, o, w, al, a))
    Zs, Os = torch.stack(zs, 1), torch.stack(os_, 1)  # (B, 7, 3)
    xs, Js, cs = [], [], []
    for link, idx, r in C.by_link:
        if not idx:
            continue
        R, o, w, al, a = frames[link - 1]
        d = (R[:, None] @ r[..., None])[..., 0]  # (B, n, 3)
        x = o[:, None] + d
        acc = a[:, None] + _cross(al[:, None], d) + _cross(w[:, None], _cross(w[:, None], d))
        cols = _cross(Zs[:, None, :link], x[:, :, None] - Os[:, None, :link])  # (B, n, link, 3)
        J = torch.cat((cols, cols.new_zeros(B, len(idx), 7 - link, 3)), 2).transpose(-1, -2)
        xs.append(x)
        Js.append(J)
        cs.append(acc)
    inv = C.inverse
    return torch.cat(xs, 1)[:, inv], torch.cat(Js, 1)[:, inv], torch.cat(cs, 1)[:, inv]


def _barrier(y: Tensor, yd: Tensor, power: float, eps: float, alpha: float, eta: float):
    """RMPflow's 1-D barrier: metric ``m`` (M = G + Xi) and force ``f``."""
    w = y ** (-power)
    vm = torch.clamp(yd, max=0.0)
    u = eps + vm * yd
    f = (power * w / y) * (alpha * w + 0.5 * yd * yd * u) - eta * w * u * yd
    return w * (u + vm * yd), f


def reference_tree(
    q: Tensor, qd: Tensor, goal: Tensor, obstacles: Tensor, C: _RefConstants
) -> Tensor:
    """Hand-fused RMPflow policy for the Panda (no weights): ``qdd (B, 7)``.

    Leaves and parameters :data:`REFERENCE_LEAVES` (the expert's, :data:`policies.franka.EXPERT_LEAVES`),
    one cylinder per sample (``obstacles (B, 1, 4)``: x, y, radius, height), the filleted cylinder
    distance (:func:`policies.franka.cylinder_distance`), the floor barrier and the speed-dependent
    joint inertia/damping of the shipped expert.
    """
    p = C.p
    x, J, c = _ref_kinematics(q, qd, C)  # (B, 25, 3), (B, 25, 3, 7), (B, 25, 3)
    v = (J @ qd[:, None, :, None])[..., 0]  # (B, 25, 3)
    # attractor on ee - goal
    pa = p["attractor"]
    e, ve, Je = x[:, 0] - goal, v[:, 0], J[:, 0]
    x2 = (e * e).sum(-1)
    beta = torch.exp(-x2 / (2 * pa["sigma"] ** 2))
    wa = (pa["w_u"] - pa["w_l"]) * beta + pa["w_l"]
    gw = (-(pa["w_u"] - pa["w_l"]) / pa["sigma"] ** 2) * beta[:, None] * e
    r = torch.sqrt(x2 + 1e-12)
    xi = (ve * gw).sum(-1, keepdim=True) * ve - 0.5 * (ve * ve).sum(-1, keepdim=True) * gw
    fa = -(pa["gain"] * torch.tanh(pa["alpha"] * r) / r)[:, None] * e - pa["eta"] * wa[:, None] * ve
    fa = fa - xi - wa[:, None] * c[:, 0]
    M = wa[:, None, None] * (Je.transpose(1, 2) @ Je)
    f = (Je.transpose(1, 2) @ fa[..., None])[..., 0]
    # 24 cylinder barriers
    po = p["obstacle"]
    xc, vc, Jc, cc = x[:, 1:], v[:, 1:], J[:, 1:], c[:, 1:]
    ob = obstacles[:, 0]
    ctr, rad, hgt = ob[:, None, :2], ob[:, None, 2], ob[:, None, 3]
    D, grad, curv = cylinder_distance(xc, ctr, rad, hgt, vc)  # filleted rim, (B, 24, 3)
    s = rad + C.radii
    y = (D - C.radii) / s
    g = grad / s[..., None]
    jrow = (g[..., None, :] @ Jc)[..., 0, :]  # (B, 24, 7)
    yd = (jrow * qd[:, None]).sum(-1)
    cy = (g * cc).sum(-1) + curv / s
    m, fo = _barrier(y, yd, 4.0, po["epsilon"], po["alpha"], po["eta"])
    M = M + jrow.transpose(1, 2) @ (m[..., None] * jrow)
    f = f + (jrow * (fo - m * cy)[..., None]).sum(1)
    # 24 floor barriers on the sphere heights
    pf = p["floor"]
    jz = Jc[..., 2, :] / pf["scale"]  # (B, 24, 7)
    yz = (xc[..., 2] - C.radii) / pf["scale"]
    mz, fz = _barrier(yz, vc[..., 2] / pf["scale"], 4.0, pf["epsilon"], pf["alpha"], pf["eta"])
    M = M + jz.transpose(1, 2) @ (mz[..., None] * jz)
    f = f + (jz * (fz - mz * cc[..., 2] / pf["scale"])[..., None]).sum(1)
    # 14 joint limits
    pj = p["joint_limit"]
    mu, fu = _barrier(C.upper - q, -qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    ml, fl = _barrier(q - C.lower, qd, 2.0, pj["epsilon"], pj["alpha"], pj["eta"])
    # speed-dependent joint inertia and damping (JointSpeedLimit), identity metric
    pd = p["damper"]
    s2 = (qd / C.vlim) ** 2
    md = C.metric0 + 2 * pd["metric_gain"] * s2
    bd = pd["damping"] + pd["damping_gain"] * s2
    M = M + torch.diag_embed(mu + ml + md + p["identity"]["scale"])
    f = f - fu + fl - bd * qd
    L, _ = torch.linalg.cholesky_ex(M)
    return torch.cholesky_solve(f[..., None], L)[..., 0]


# --------------------------------------------------------------------------------------------------
# States
# --------------------------------------------------------------------------------------------------


def _states(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    from rmp_envs.franka.env import tasks_for_protocol

    tasks = tasks_for_protocol(seed, min(batch, 50), "train")
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(tasks), batch)
    return {
        "q": np.stack([tasks[i]["q"] for i in idx]),
        "qd": 0.3 * rng.standard_normal((batch, 7)),
        "goal": np.stack([tasks[i]["goal"] for i in idx]),
        "obstacles": np.stack([tasks[i]["obstacles"] for i in idx]),
    }


# --------------------------------------------------------------------------------------------------
# Benchmarks
# --------------------------------------------------------------------------------------------------


def aten_calls(fn: Callable[[], object]) -> int:
    """ATen operator calls (torch profiler events ``aten::*``, nested ones included) of ``fn()``."""
    with torch.profiler.profile() as prof:
        fn()
    return sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))


def compile_policy(policy) -> None:
    """The policy's compiled path: :meth:`policies.rmp_policy.RMPPolicy.compile` where the
    policy class defines it, else ``act`` replaced by ``torch.compile(act, dynamic=False)``."""
    from policies.rmp_policy import RMPPolicy

    if getattr(RMPPolicy, "compile", None) is not torch.nn.Module.compile:
        policy.compile()
    else:
        policy.act = torch.compile(policy.act, dynamic=False)


def bench_expert(batch: int = 10_000, repeats: int = 5, compiled: bool = True) -> dict:
    """Expert throughput (states/s at ``batch``) and one-``predict`` latency (s), eager and
    compiled, against the reference tree; compile times (s)."""
    from benchmarks.bench_rmp import interleaved_medians
    from policies.franka import franka_policy

    policy = franka_policy("expert", ENV_ID)
    plain = franka_policy("expert", ENV_ID).set_tracing(False)
    big = _states(batch)
    obs, _ = policy.as_tensors(big)
    one = {k: v[0] for k, v in _states(1, seed=1).items()}
    C = _RefConstants(torch.float32)
    ref_args = (obs["q"], obs["qd"], obs["goal"], obs["obstacles"][:, :1])
    obs1, _ = policy.as_tensors(one)
    ref_one_args = (obs1["q"], obs1["qd"], obs1["goal"], obs1["obstacles"][:, :1])
    out: dict[str, float] = {}
    with torch.no_grad():  # each figure timed in turns with its references (interleaved_medians)
        t = interleaved_medians(
            {
                "batch_eager": lambda: policy.act(obs),
                "batch_plain": lambda: plain.act(obs),
                "ref_batch_eager": lambda: reference_tree(*ref_args, C),
            },
            repeats,
            warmup=1,
        )
        out.update({k: batch / v for k, v in t.items()})
        out.update(
            interleaved_medians(
                {
                    "predict_eager": lambda: policy.predict(one),
                    "predict_plain": lambda: plain.predict(one),
                    "ref_one_eager": lambda: reference_tree(*ref_one_args, C),
                },
                repeats,
                min_time=0.05,
            )
        )
        out["aten_calls_predict"] = aten_calls(lambda: policy.predict(one))
    if compiled:
        t0 = time.perf_counter()
        compile_policy(policy)
        with torch.no_grad():
            policy.act(obs)
            out["compile_s_batch"] = time.perf_counter() - t0
            t0 = time.perf_counter()
            policy.predict(one)
            out["compile_s_one"] = time.perf_counter() - t0
        ref = torch.compile(reference_tree, dynamic=False)
        t0 = time.perf_counter()
        with torch.no_grad():
            ref(*ref_args, C)
            ref(*ref_one_args, C)
            out["ref_compile_s"] = time.perf_counter() - t0
            # the compiled figures in turns with the compiled reference, as the eager ones
            t = interleaved_medians(
                {"batch": lambda: policy.act(obs), "ref": lambda: ref(*ref_args, C)},
                repeats,
                warmup=1,
            )
            out["batch_compiled"], out["ref_batch_compiled"] = batch / t["batch"], batch / t["ref"]
            t = interleaved_medians(
                {"one": lambda: policy.predict(one), "ref": lambda: ref(*ref_one_args, C)},
                repeats,
                min_time=0.02,
            )
            out["predict_compiled"], out["ref_one_compiled"] = t["one"], t["ref"]
    return out


def bc_step_fn(
    batch: int = 200, tracing: bool = True, flat: bool = True, rows: bool = False
) -> Callable[[], None]:
    """One rmpfusion behaviour-cloning step (Adam, lr 3e-3, MSE to the expert's acceleration)
    as the pipeline takes it (:func:`benchmarks.bench_rmp.bc_step_fn`: ``batch`` rows drawn from
    2,000 states), as a function (``rows=True``: through ``dataset_act``, as
    :class:`benchmarks.train.Fitter` trains; ``tracing=False``: the lean path off;
    ``flat=False``: ``torch.optim`` on the separate parameter tensors)."""
    from benchmarks.bench_rmp import bc_step_fn as step_fn
    from policies.franka import franka_policy

    policy = franka_policy("rmpfusion", ENV_ID, seed=0).set_tracing(tracing)
    expert = franka_policy("expert", ENV_ID)
    obs, _ = policy.as_tensors(_states(2000, seed=2))
    with torch.no_grad():
        target = expert.act(obs)
    return step_fn(policy, obs, target, "adam", 3e-3, batch=batch, rows=rows, flat=flat)


def bench_bc_step(repeats: int = 20) -> dict[str, float]:
    """Seconds per BC step (:func:`bc_step_fn`): ``pipeline`` (through ``dataset_act``, as the
    pipeline trains), ``lean`` (without it), ``off`` (lean path off) and ``per-parameter`` (the
    separate-tensor optimizer), timed in turns."""
    from benchmarks.bench_rmp import interleaved_medians

    fns = {
        "pipeline": bc_step_fn(rows=True),
        "lean": bc_step_fn(),
        "off": bc_step_fn(tracing=False),
        "per-parameter": bc_step_fn(flat=False),
    }
    return interleaved_medians(fns, repeats, warmup=1)


def _ppo_rate(
    timesteps: int,
    seed: int,
    n_envs: int,
    time_cost: float,
    projection=None,
    tracing: bool = True,
    warmup: int = 0,
    **hyper,
) -> dict[str, float]:
    from stable_baselines3.common.env_util import make_vec_env

    import rmp_envs  # noqa: F401
    from policies.lyapunov_ppo import LyapunovPPO
    from policies.sb3 import RMPActorCriticPolicy
    from rmp_envs.wrappers import TimeCost

    log_std = hyper.pop("log_std_init")
    trainable = hyper.pop("trainable", ())
    env = make_vec_env(
        ENV_ID, n_envs=n_envs, seed=seed, wrapper_class=TimeCost,
        wrapper_kwargs={"cost_per_second": time_cost},
    )  # fmt: skip
    model = LyapunovPPO(  # lyapunov=None: plain SB3 PPO
        RMPActorCriticPolicy,
        env,
        seed=seed,
        verbose=0,
        policy_kwargs={
            "base_name": "rmpfusion",
            "base_env_id": ENV_ID,
            "base_config": {"seed": seed},
            "log_std_init": log_std,
            "trainable": trainable,
        },
        **hyper,
    )
    model.policy.base.set_tracing(tracing)
    if projection is not None:
        model.lyapunov, model.lyapunov_states = projection
    if warmup:  # untimed: the first updates (first calls, the lean path's recordings)
        model.learn(total_timesteps=warmup, progress_bar=False)
    start = model.num_timesteps
    t0 = time.perf_counter()
    model.learn(total_timesteps=timesteps, progress_bar=False, reset_num_timesteps=not warmup)
    wall = time.perf_counter() - t0
    env.close()
    steps = model.num_timesteps - start
    return {"steps": steps, "seconds": wall, "steps_per_s": steps / wall}


def bench_ppo(timesteps: int = 2048, seed: int = 0) -> dict:
    """Env steps/s of PPO fine-tuning rmpfusion on FrankaObstacle (rollouts and updates) with the
    pipeline's settings (:class:`benchmarks.tasks.FinetuneProtocol`: 8 envs in lockstep), plain
    (``steps_per_s``) and with the pipeline's Lyapunov projection after every update
    (``lyapunov_steps_per_s``: :class:`policies.lyapunov_ppo.LyapunovPPO` with the deterministic
    rollouts of 8 tasks per update), both training what the protocol trains (``trainable``,
    returned as ``trainable``), the projection also with every parameter trainable
    (``lyapunov_all_steps_per_s``, the session-5 protocol), with the lean path off
    (``lyapunov_plain_steps_per_s``), the projection's steady state (timed after one untimed
    update: ``lyapunov_steady_steps_per_s``, lean path off
    ``lyapunov_steady_plain_steps_per_s``), and with the first protocol's (one env, 1024-step
    updates, minibatch 64, 10 epochs, all parameters) as the baseline in the same process
    (``baseline_steps_per_s``)."""
    from benchmarks.evaluate import lyapunov_rtol
    from benchmarks.finetune import FinetuneConfig
    from benchmarks.generate import franka_tasks
    from benchmarks.ppo_eval import RolloutStates
    from policies.lyapunov_ppo import LyapunovProjection
    from rmp_envs.franka.env import FrankaObstacleEnv

    ft = FinetuneConfig().cell_settings(ENV_ID, "rmpfusion")
    hyper = dict(
        n_steps=ft.n_steps, batch_size=ft.batch_size, n_epochs=ft.n_epochs,
        learning_rate=ft.learning_rate, gamma=ft.gamma, gae_lambda=ft.gae_lambda,
        log_std_init=ft.log_std_init, trainable=ft.trainable,
    )  # fmt: skip
    out: dict = {"trainable": ft.trainable}
    out.update(_ppo_rate(timesteps, seed, ft.n_envs, ft.time_cost, **hyper))
    tasks = franka_tasks(seed, 40, layout="train")

    def projection():  # a fresh state source per run: every run sees the same episodes
        return (
            LyapunovProjection(
                dt=FrankaObstacleEnv().dt, rtol=lyapunov_rtol(ENV_ID), margin=ft.lyapunov_margin,
                max_steps=ft.projection_steps,
            ),
            RolloutStates(ENV_ID, tasks, ft.n_eval_episodes, seed),
        )  # fmt: skip

    def lyapunov_rate(tracing: bool = True, warmup: int = 0, **kw) -> float:
        args = (timesteps, seed, ft.n_envs, ft.time_cost, projection(), tracing, warmup)
        return _ppo_rate(*args, **{**hyper, **kw})["steps_per_s"]

    out["lyapunov_steps_per_s"] = lyapunov_rate()
    out["lyapunov_plain_steps_per_s"] = lyapunov_rate(False)
    # steady state (as in a 200k-step run): timed after one untimed update, both paths
    update = ft.n_steps * ft.n_envs
    out["lyapunov_steady_steps_per_s"] = lyapunov_rate(True, update)
    out["lyapunov_steady_plain_steps_per_s"] = lyapunov_rate(False, update)
    out["lyapunov_all_steps_per_s"] = lyapunov_rate(trainable=())
    base = _ppo_rate(
        timesteps, seed, 1, 0.0, n_steps=1024, batch_size=64, n_epochs=10, learning_rate=3e-4,
        gamma=0.99, log_std_init=0.0,
    )  # fmt: skip
    out["baseline_steps_per_s"] = base["steps_per_s"]
    return out


def bench_pinocchio(repeats: int = 5) -> dict[str, float] | None:
    """One-state kinematics of the 25 points: Pinocchio (frame Jacobians + classical
    accelerations, C++) against :func:`policies.panda.panda_points` (torch, float64 and float32).

    Returns ``None`` when ``pinocchio`` is not installed. The Pinocchio model is built from
    :mod:`policies.panda`'s constants (7 revolute-z joints, 25 frames), its results are checked
    against the torch path (max abs difference reported).
    """
    try:
        import pinocchio as pin
    except ImportError:
        return None
    from policies import panda

    model = pin.Model()
    parent = 0
    for i in range(1, 8):
        R = np.array(panda._quat_to_mat(panda.BODY_QUAT[i]))
        placement = pin.SE3(R, np.array(panda.BODY_POS[i]))
        if i == 1:
            R0 = np.array(panda._quat_to_mat(panda.BODY_QUAT[0]))
            placement = pin.SE3(R0, np.array(panda.BODY_POS[0])) * placement
        parent = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    frames = []
    offsets = (panda.EE_OFFSET, *panda.CONTROL_POINT_OFFSETS)
    for k, (link, off) in enumerate(zip(panda.POINT_LINKS, offsets, strict=True)):
        fr = pin.Frame(f"p{k}", link, 0, pin.SE3(np.eye(3), np.array(off)), pin.FrameType.OP_FRAME)
        frames.append(model.addFrame(fr))
    data = model.createData()
    rng = np.random.default_rng(0)
    q = rng.uniform(-1, 1, 7)
    qd = rng.uniform(-1, 1, 7)
    zero = np.zeros(7)
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def kin():
        pin.forwardKinematics(model, data, q, qd, zero)
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        xs = [data.oMf[f].translation for f in frames]
        Js = [pin.getFrameJacobian(model, data, f, world)[:3] for f in frames]
        acc = [pin.getFrameClassicalAcceleration(model, data, f, world).linear for f in frames]
        return xs, Js, acc

    xs, Js, acc = kin()
    qt, qdt = torch.tensor(q)[None], torch.tensor(qd)[None]
    x, J, c = panda.panda_points(qt, qdt)
    err = max(
        float(np.abs(np.array(xs) - x[0].numpy()).max()),
        float(np.abs(np.array(Js) - J[0].numpy()).max()),
        float(np.abs(np.array(acc) - c[0].numpy()).max()),
    )
    q32, qd32 = qt.float(), qdt.float()
    with torch.no_grad():
        t_torch64 = _median_time(lambda: panda.panda_points(qt, qdt), repeats, 50)
        t_torch32 = _median_time(lambda: panda.panda_points(q32, qd32), repeats, 50)

    def kin_to_torch():
        xs, Js, acc = kin()
        return (
            torch.from_numpy(np.array(xs)),
            torch.from_numpy(np.array(Js)),
            torch.from_numpy(np.array(acc)),
        )

    return {
        "pinocchio_s": _median_time(kin, repeats, 50),
        "pinocchio_to_torch_s": _median_time(kin_to_torch, repeats, 50),
        "torch64_s": t_torch64,
        "torch32_s": t_torch32,
        "max_abs_diff": err,
    }


def bench_env_steps(
    n_steps: int = 1000, repeats: int = 5, n_obstacles: int = 1, seed: int = 0
) -> dict[str, float]:
    """Env steps/s of ``FrankaObstacleEnv`` under uniform random actions within the bounds.

    Args:
        n_steps: steps per repeat (the env is reset whenever an episode ends; resets are timed too).
        repeats: number of timed repeats; the median is reported.
        n_obstacles: obstacles in the task.
        seed: seed of the env and of the action sampler.

    Returns:
        ``{"steps_per_s": median, "min": ..., "max": ..., "sim_seconds_per_s": ...}``.
    """
    from rmp_envs.franka.env import FrankaObstacleEnv

    env = FrankaObstacleEnv(n_obstacles=n_obstacles, layout="random")
    env.action_space.seed(seed)
    rng = np.random.default_rng(seed)
    env.reset(seed=seed)
    # a fixed pool of random actions (scaled so that episodes are not all collisions at once)
    actions = (
        rng.uniform(-1.0, 1.0, (n_steps, 7)) * 0.3 * env.action_space.high.astype(np.float64)
    ).astype(np.float32)
    rates = []
    for _ in range(repeats):
        env.reset()
        start = time.perf_counter()
        for a in actions:
            _, _, terminated, _, _ = env.step(a)
            if terminated:
                env.reset()
        rates.append(n_steps / (time.perf_counter() - start))
    env.close()
    median = statistics.median(rates)
    return {
        "steps_per_s": median,
        "min": min(rates),
        "max": max(rates),
        "sim_seconds_per_s": median * env.control_period,
    }


def bench_rollout(n_train: int = 110, n_test: int = 20) -> dict[str, float]:
    """Wall time of lockstep expert rollouts (10 s episodes) on the protocol's task counts."""
    from policies.franka import franka_policy
    from rmp_envs.franka.env import tasks_for_protocol
    from rmp_envs.franka.vector import rollout_tasks as rollout

    tasks = tasks_for_protocol(0, n_train, "train") + tasks_for_protocol(1, n_test, "test")
    policy = franka_policy("expert", ENV_ID)
    t0 = time.perf_counter()
    # the expert leaves the bounds on a few % of tasks
    r = rollout(policy, tasks, action_bounds="clip")
    wall = time.perf_counter() - t0
    return {
        "trajectories": len(tasks),
        "seconds": wall,
        "env_steps": int(r["length"].sum()),
        "success": float(r["success"].mean()),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--batch", type=int, default=10_000)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--no-compile", action="store_true", help="skip the compiled paths")
    parser.add_argument("--ppo-steps", type=int, default=2048, help="0 skips the PPO figure")
    parser.add_argument("--pinocchio", action="store_true")
    parser.add_argument("--skip-env", action="store_true")
    parser.add_argument("--skip-rollout", action="store_true")
    parser.add_argument("--steps", type=int, default=1000, help="env steps per repeat")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    th = f"{args.threads} thread(s), float32, median of {args.repeats}"
    ex = bench_expert(args.batch, args.repeats, compiled=not args.no_compile)
    b, rb = ex["batch_eager"], ex["ref_batch_eager"]
    print(
        f"expert batch {args.batch:,} eager: {b:,.0f} states/s; reference tree {rb:,.0f} states/s "
        f"(ratio {b / rb:.2f}) [{th}]"
    )
    p, r1 = ex["predict_eager"], ex["ref_one_eager"]
    print(
        f"  lean path off (plain eager): {ex['batch_plain']:,.0f} states/s (lean path "
        f"{b / ex['batch_plain']:.2f}x faster)"
    )
    print(
        f"expert one predict eager: {p * 1e3:.3f} ms ({ex['aten_calls_predict']} aten calls); "
        f"reference tree one state {r1 * 1e3:.3f} ms (ratio {r1 / p:.2f})"
    )
    print(
        f"  lean path off (plain eager): {ex['predict_plain'] * 1e3:.3f} ms (lean path "
        f"{ex['predict_plain'] / p:.2f}x faster)"
    )
    if not args.no_compile:
        b, rb = ex["batch_compiled"], ex["ref_batch_compiled"]
        print(
            f"expert batch {args.batch:,} compiled: {b:,.0f} states/s; compiled reference "
            f"{rb:,.0f} states/s (ratio {b / rb:.2f})"
        )
        p, r1 = ex["predict_compiled"], ex["ref_one_compiled"]
        print(
            f"expert one predict compiled: {p * 1e3:.3f} ms; compiled reference one state "
            f"{r1 * 1e3:.3f} ms (ratio {r1 / p:.2f})"
        )
        print(
            f"compile time: expert batch {ex['compile_s_batch']:.1f} s + one state "
            f"{ex['compile_s_one']:.1f} s; reference {ex['ref_compile_s']:.1f} s"
        )
    steps = bench_bc_step(repeats=4 * args.repeats)
    bc, bc_lean = steps["pipeline"], steps["lean"]
    bc_off, bc_sep = steps["off"], steps["per-parameter"]
    print(
        f"rmpfusion BC step batch 200 (Adam): {bc * 1e3:.2f} ms; without dataset_act "
        f"{bc_lean * 1e3:.2f} ms (dataset_act {bc_lean / bc:.2f}x faster); without it, lean path "
        f"off {bc_off * 1e3:.2f} ms (lean path {bc_off / bc_lean:.2f}x faster) and per-parameter "
        f"optimizer {bc_sep * 1e3:.2f} ms (flat parameter buffer {bc_sep / bc_lean:.2f}x faster)"
    )
    if args.ppo_steps:
        ppo = bench_ppo(args.ppo_steps)
        print(
            "PPO fine-tuning rmpfusion (SB3, the pipeline's FinetuneProtocol: 8 envs, trainable "
            f"{list(ppo['trainable']) or 'all'}): "
            f"{ppo['steps_per_s']:.0f} env steps/s ({ppo['steps']} steps in {ppo['seconds']:.1f} s); "
            f"one env, 1024-step updates: {ppo['baseline_steps_per_s']:.0f} "
            f"(ratio {ppo['steps_per_s'] / ppo['baseline_steps_per_s']:.2f}); with the Lyapunov "
            f"projection (LyapunovPPO, as the pipeline runs it): {ppo['lyapunov_steps_per_s']:.0f} "
            f"(lean path off: {ppo['lyapunov_plain_steps_per_s']:.0f}; after one untimed update "
            f"{ppo['lyapunov_steady_steps_per_s']:.0f}, lean path off "
            f"{ppo['lyapunov_steady_plain_steps_per_s']:.0f}); "
            f"the same training every parameter: {ppo['lyapunov_all_steps_per_s']:.0f}"
        )
    if args.pinocchio:
        pn = bench_pinocchio(args.repeats)
        if pn is None:
            print("pinocchio: not installed (pip install pin)")
        else:
            print(
                f"one-state kinematics of 25 points: pinocchio {pn['pinocchio_s'] * 1e6:.0f} us "
                f"({pn['pinocchio_to_torch_s'] * 1e6:.0f} us with the copy to torch), torch "
                f"float64 {pn['torch64_s'] * 1e6:.0f} us, float32 {pn['torch32_s'] * 1e6:.0f} us; "
                f"max abs difference {pn['max_abs_diff']:.1e}"
            )
    if not args.skip_env:
        res = bench_env_steps(args.steps, args.repeats)
        print(
            f"FrankaObstacleEnv: {res['steps_per_s']:.0f} steps/s median of {args.repeats} "
            f"(min {res['min']:.0f}, max {res['max']:.0f}); "
            f"{res['sim_seconds_per_s']:.1f} simulated s per wall s"
        )
    if not args.skip_rollout:
        ro = bench_rollout()
        print(
            f"lockstep expert rollouts: {ro['trajectories']} trajectories of up to 10 s in "
            f"{ro['seconds']:.1f} s wall ({ro['env_steps']} env steps, success {ro['success']:.3f})"
        )


if __name__ == "__main__":
    main()
