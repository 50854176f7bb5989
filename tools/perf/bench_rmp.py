"""Speed of the shipped 2d2level RMP-trees* against a plain hand-written torch tree (a script).

Figures (one torch thread by default, float32, median of repeats after warm-up,
``time.perf_counter``; the reference is timed in the same process, so the ratios are what to
compare across machines):

1. ``2d2level expert, batch 10,000``: ``make_policy("expert", "2d2level").act(obs)`` under
   ``torch.inference_mode`` (observation adapter + grouped tree + resolve), states/s, and the ratio
   to :func:`plain_tree`, a hand-written batched torch RMPflow tree of the same shape (attractor,
   two obstacle barriers, closed-form 2x2 solve; no weights) on the same observation tensors.
   Target >= 1.0x. At this batch the lean path replays its recording on contiguous ``(B,)``
   columns (:mod:`policies.columns`); also printed: the same recording replayed batch-first
   (``columns`` off).
2. ``one predict``: ``expert.predict(obs)`` for one numpy observation (conversion included), us.
   Target <= 300 us eager.
3. ``BC step``: the 2d2level ``rmpfusion`` learner as :class:`benchmarks.algorithms.bc.Fitter` trains
   it (:func:`bc_step_fn`): a minibatch of 200 rows of a 2,000-state dataset, evaluated through
   ``dataset_act`` (:class:`policies.tracing.DatasetAct`: the parameter-independent part
   computed once for the dataset), MSE on the acceleration, backward, ``RMSprop`` step
   (:class:`benchmarks.algorithms.bc.BCOptimizer`: torch.optim's ``foreach`` update written out on one
   flat parameter buffer), ms.
   Target <= 3 ms.
4. The compiled path (:meth:`policies.rmp_policy.RMPPolicy.compile`): the same figures 1-2 and
   the compile times (first call per shape).

Eager is the default path of ``act``: the lean path of :mod:`policies.tracing` (the eager aten
ops replayed from a recording, bitwise the same results). The BC-step variants are timed in
turns (:func:`interleaved_medians`). Also printed: the BC step without ``dataset_act``, and with
``torch.optim`` on the separate parameter tensors instead of the flat buffer, figures 1-3 with the lean
path off (``set_tracing(False)``: plain eager, Python around every op) and their ratio, the
unrolled reference tree (``tests/point2d_reference.py``) for figure 1-2, and the number of aten calls of one
eager ``predict`` (``torch.profiler``). ``--profile`` adds the profiler tables.

Usage::

    python -m tools.perf.bench_rmp [--threads 1] [--repeats 9] [--no-compile] [--profile]
"""

from __future__ import annotations

import argparse
import statistics
import time
from collections.abc import Callable

import numpy as np
import torch

ENV_ID = "rmp_envs/2d2level-v0"


def make_obs(B: int, dtype: torch.dtype = torch.float32, seed: int = 0) -> dict[str, torch.Tensor]:
    """2d2level-like observations: states outside both obstacles, random velocities and goals."""
    g = torch.Generator().manual_seed(seed)
    ang = torch.rand(B, generator=g, dtype=torch.float64) * 6.283
    rad = 1.0 + torch.rand(B, generator=g, dtype=torch.float64) * 2.0
    q = torch.stack([rad * torch.cos(ang), rad * torch.sin(ang)], -1)
    obstacles = torch.tensor([[0.0, 0.0, 0.6], [4.0, 4.0, 0.5]], dtype=torch.float64)
    obs = {
        "q": q,
        "qd": torch.randn(B, 2, generator=g, dtype=torch.float64),
        "goal": torch.tensor([-3.0, 3.0], dtype=torch.float64).expand(B, 2).clone(),
        "obstacles": obstacles.expand(B, 2, 3).clone(),
    }
    return {k: v.to(dtype) for k, v in obs.items()}


# ---------------------------------------------------------------------------- reference


def baseline_rmpflow(
    q,
    qd,
    aux,
    *,
    gain=10.0,
    alpha=1.0,
    eta=2.0,
    w_u=10.0,
    w_l=1.0,
    sigma=1.0,
    eps=1e-6,
    c_eps=0.2,
    c_alpha=1e-5,
    c_eta=0.0,
    scale=0.0,
):
    """RMPflow on the 2d2level shape with unit weights, written inline (GoalAttractor and
    CollisionAvoidance forms, optional identity metric ``scale``). ``aux``: ``goal``, ``c1, r1,
    c2, r2``. Returns qdd ``(B, 2)``."""
    x = q - aux["goal"]
    x2 = (x * x).sum(-1)
    beta = torch.exp(-x2 / (2 * sigma**2))
    w = (w_u - w_l) * beta + w_l
    gw = (-(w_u - w_l) / sigma**2) * beta[:, None] * x
    r = torch.sqrt(x2 + eps**2)
    v2 = (qd * qd).sum(-1)
    xi = (qd * gw).sum(-1, keepdim=True) * qd - 0.5 * v2[:, None] * gw
    f = -(gain * torch.tanh(alpha * r) / r)[:, None] * x - (eta * w)[:, None] * qd - xi
    m00 = w + scale
    m11 = w + scale
    m01 = torch.zeros_like(w)
    for c_key, r_key in (("c1", "r1"), ("c2", "r2")):
        s = aux[r_key]
        e = q - aux[c_key]
        n = e.norm(dim=-1)
        u = e / n[:, None]
        d = n / s - 1.0
        J = u / s[:, None]
        dd = (J * qd).sum(-1)
        uv = (u * qd).sum(-1)
        curv = (v2 - uv * uv) / n / s
        wd = d ** (-4.0)
        dw = -4.0 * wd / d
        vm = torch.clamp(dd, max=0.0)
        uu = c_eps + vm * dd
        g = wd * uu
        m = g + dd * wd * vm
        fo = -(c_alpha * wd * dw) - c_eta * g * dd - 0.5 * dd * dd * uu * dw
        f = f + J * (fo - m * curv)[:, None]
        m00 = m00 + m * J[:, 0] * J[:, 0]
        m11 = m11 + m * J[:, 1] * J[:, 1]
        m01 = m01 + m * J[:, 0] * J[:, 1]
    det = m00 * m11 - m01 * m01
    return torch.stack(
        ((m11 * f[:, 0] - m01 * f[:, 1]) / det, (m00 * f[:, 1] - m01 * f[:, 0]) / det), -1
    )


def plain_tree(obs: dict[str, torch.Tensor]) -> torch.Tensor:
    """The reference: :func:`baseline_rmpflow` with the 2d2level expert's attractor parameters,
    on the observation tensors (the same input as the policy)."""
    from policies.tasks.point2d import ATTRACTOR

    o = obs["obstacles"]
    aux = {"goal": obs["goal"], "c1": o[:, 0, :2], "r1": o[:, 0, 2], "c2": o[:, 1, :2]}
    aux["r2"] = o[:, 1, 2]
    return baseline_rmpflow(obs["q"], obs["qd"], aux, **ATTRACTOR)


# ---------------------------------------------------------------------------- timing


CLOCK: Callable[[], float] = time.perf_counter


def bc_step_fn(
    learner,
    data: dict[str, torch.Tensor],
    target: torch.Tensor,
    optimizer: str,
    lr: float,
    *,
    batch: int = 200,
    rows: bool = False,
    flat: bool = True,
    warmup: int = 5,
) -> Callable[[], None]:
    """One behaviour-cloning step of ``learner`` as :class:`benchmarks.algorithms.bc.Fitter` takes it:
    a minibatch of ``batch`` row indices drawn from ``data`` (a seeded generator), the MSE to
    ``target`` on those rows, backward, the optimizer on one flat parameter buffer
    (:class:`benchmarks.algorithms.bc.BCOptimizer`).

    Args:
        rows: Evaluate through ``learner.dataset_act(data, batch)`` (as the pipeline trains);
            ``False``: ``learner.act`` on the gathered rows.
        flat: ``False``: ``torch.optim`` on the separate parameter tensors.
        warmup: Steps taken before returning (the lean path's recording, the optimizer).
    """
    from benchmarks.algorithms.bc import BCOptimizer

    opt = BCOptimizer(list(learner.parameters()), optimizer, lr, flat=flat)
    act = learner.dataset_act(data, batch) if rows else None
    n = int(target.shape[0])
    g = torch.Generator().manual_seed(0)

    def step():
        idx = torch.randint(0, n, (batch,), generator=g)
        if act is not None:
            pred = act(idx)
        else:
            pred = learner.act({k: v.index_select(0, idx) for k, v in data.items()})
        opt.zero_grad()
        loss = ((pred - target.index_select(0, idx)) ** 2).mean()
        loss.backward()
        opt.step()

    for _ in range(warmup):
        step()
    return step


def median_time(
    fn: Callable[[], object], repeats: int, warmup: int = 3, min_time: float = 0.0
) -> float:
    """Median time of ``fn`` in seconds over ``repeats`` runs after ``warmup`` runs.

    The clock is :data:`CLOCK`: wall time (``time.perf_counter``, the default) or, with
    ``--clock cpu``, the process's CPU time (``time.process_time``; with one torch thread it is
    the wall time the call would take on an idle core, robust to other processes sharing it).
    For fast calls each timed sample loops ``fn`` until ``min_time`` has passed and divides.
    """
    for _ in range(warmup):
        fn()
    inner = 1
    if min_time > 0:
        t0 = CLOCK()
        fn()
        one = max(CLOCK() - t0, 1e-7)
        inner = max(1, int(min_time / one))
    samples = []
    for _ in range(repeats):
        t0 = CLOCK()
        for _ in range(inner):
            fn()
        samples.append((CLOCK() - t0) / inner)
    return statistics.median(samples)


def interleaved_medians(
    fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 3, min_time: float = 0.0
) -> dict[str, float]:
    """:func:`median_time` of several variants, timed in turns: each repeat times every variant
    once, so a machine whose speed drifts (other processes, a shared host: phases of 1.5-2x seen
    on this project's machine) slows them alike and their ratios stay fair.

    Returns:
        Variant name -> median seconds per call.
    """
    inner = {}
    for name, fn in fns.items():
        for _ in range(warmup):
            fn()
        inner[name] = 1
        if min_time > 0:
            t0 = CLOCK()
            fn()
            inner[name] = max(1, int(min_time / max(CLOCK() - t0, 1e-7)))
    samples: dict[str, list[float]] = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = CLOCK()
            for _ in range(inner[name]):
                fn()
            samples[name].append((CLOCK() - t0) / inner[name])
    return {name: statistics.median(v) for name, v in samples.items()}


def _single(obs: dict[str, torch.Tensor]) -> dict[str, np.ndarray]:
    return {k: v[0].numpy() for k, v in obs.items()}


def aten_calls(fn: Callable[[], object]) -> int:
    """Number of aten operator calls (nested ones included) of one call of ``fn``."""
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        fn()
    return sum(e.count for e in prof.key_averages() if e.key.startswith("aten::"))


def main(argv=None) -> None:
    from policies.columns import ColumnReplay

    from policies import make_policy
    from tests.point2d_reference import unrolled_policy

    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--threads", type=int, default=1, help="torch intra-op threads (default 1)")
    ap.add_argument("--repeats", type=int, default=9, help="timed repeats per figure (>= 7)")
    ap.add_argument("--no-compile", action="store_true", help="skip the compiled path")
    ap.add_argument(
        "--clock",
        choices=("wall", "cpu"),
        default="wall",
        help="wall time (default) or process CPU time (for a machine shared with other jobs)",
    )
    ap.add_argument("--profile", action="store_true", help="print torch.profiler tables too")
    args = ap.parse_args(argv)
    repeats = max(7, args.repeats)
    torch.set_num_threads(args.threads)
    global CLOCK
    CLOCK = time.process_time if args.clock == "cpu" else time.perf_counter
    print(
        f"torch {torch.__version__}, threads {torch.get_num_threads()}, repeats {repeats} "
        f"(median), {args.clock} clock"
    )

    expert = make_policy("expert", ENV_ID)
    unrolled = unrolled_policy("expert", ENV_ID, 2)
    big = make_obs(10_000)
    one = _single(make_obs(1, seed=3))
    one_t = make_obs(1, seed=3)

    def batch_fn(policy):
        def run():
            with torch.inference_mode():
                return policy.act(big)

        return run

    def ref_batch():
        with torch.inference_mode():
            return plain_tree(big)

    def ref_one():
        with torch.inference_mode():
            return plain_tree(one_t)

    plain = make_policy("expert", ENV_ID).set_tracing(False)
    rows = make_policy("expert", ENV_ID).set_tracing(True, columns=False)  # batch-first replay
    # each figure in turns with its references (interleaved_medians)
    b = interleaved_medians(
        {
            "ref": ref_batch,
            "expert": batch_fn(expert),
            "rows": batch_fn(rows),
            "off": batch_fn(plain),
            "unrolled": batch_fn(unrolled),
        },
        repeats,
    )
    t_ref, t_exp, t_off, t_unr = b["ref"], b["expert"], b["off"], b["unrolled"]
    t_rows = b["rows"]
    with torch.inference_mode():
        entry = expert._traced._traces[expert._traced._signature(big)][0]
    columns = (
        f"{entry.n_ops} column ops"
        if isinstance(entry, ColumnReplay)
        else f"refused: {expert.column_failures}"
    )
    one_fns = {
        "expert": lambda: expert.predict(one),
        "off": lambda: plain.predict(one),
        "unrolled": lambda: unrolled.predict(one),
        "ref": ref_one,
    }
    one_t = interleaved_medians(one_fns, repeats, min_time=0.05)
    lat, lat_off, lat_unr, lat_ref = (one_t[k] * 1e6 for k in ("expert", "off", "unrolled", "ref"))
    calls = aten_calls(lambda: expert.predict(one))

    data = make_obs(2000, seed=1)
    target = torch.randn(2000, 2, generator=torch.Generator().manual_seed(2))

    def bc_step(learner, **kw):
        return bc_step_fn(learner, data, target, "rmsprop", 1e-3, **kw)

    steps = interleaved_medians(
        {
            "pipeline": bc_step(make_policy("rmpfusion", ENV_ID, seed=0), rows=True),
            "lean": bc_step(make_policy("rmpfusion", ENV_ID, seed=0)),
            "off": bc_step(make_policy("rmpfusion", ENV_ID, seed=0).set_tracing(False)),
            "per-parameter": bc_step(make_policy("rmpfusion", ENV_ID, seed=0), flat=False),
        },
        repeats,
        min_time=0.1,
    )
    t_step, t_step_lean, t_step_off, t_step_sep = (
        steps[k] * 1e3 for k in ("pipeline", "lean", "off", "per-parameter")
    )

    print("\n2d2level, float32                          eager        target")
    print(
        f"expert, batch 10,000          {10_000 / t_exp:14,.0f} states/s  "
        f"= {t_ref / t_exp:.2f}x plain torch tree ({10_000 / t_ref:,.0f}/s); target >= 1.0x"
    )
    print(f"  column replay               {columns}")
    print(
        f"  batch-first replay          {10_000 / t_rows:14,.0f} states/s  = {t_ref / t_rows:.2f}x "
        f"(columns off; the column replay {t_rows / t_exp:.2f}x faster)"
    )
    print(
        f"  lean path off (plain eager) {10_000 / t_off:14,.0f} states/s  = {t_ref / t_off:.2f}x "
        f"(lean path {t_off / t_exp:.2f}x faster)"
    )
    print(f"  unrolled reference tree     {10_000 / t_unr:14,.0f} states/s  = {t_ref / t_unr:.2f}x")
    print(
        f"expert, one predict           {lat:14.1f} us        (plain tree {lat_ref:.1f} us, "
        f"unrolled {lat_unr:.1f} us); target <= 300 us"
    )
    print(
        f"  lean path off (plain eager) {lat_off:14.1f} us        "
        f"(lean path {lat_off / lat:.2f}x faster)"
    )
    print(f"  aten calls per predict      {calls:14d}")
    print(f"rmpfusion BC step, batch 200  {t_step:14.2f} ms        (RMSprop); target <= 3 ms")
    print(
        f"  without dataset_act         {t_step_lean:14.2f} ms        "
        f"(dataset_act {t_step_lean / t_step:.2f}x faster)"
    )
    print(
        f"  lean path off (plain eager) {t_step_off:14.2f} ms        "
        f"(lean path {t_step_off / t_step_lean:.2f}x faster)"
    )
    print(
        f"  per-parameter optimizer     {t_step_sep:14.2f} ms        "
        f"(flat parameter buffer {t_step_sep / t_step_lean:.2f}x faster; both without "
        "dataset_act)"
    )

    if not args.no_compile:
        comp = make_policy("expert", ENV_ID).compile()
        t0 = time.perf_counter()  # compile times are wall times
        with torch.inference_mode():
            comp.act(big)
        c_big = time.perf_counter() - t0
        t0 = time.perf_counter()
        comp.predict(one)
        c_one = time.perf_counter() - t0
        t_c = median_time(batch_fn(comp), repeats)
        lat_c = median_time(lambda: comp.predict(one), repeats, min_time=0.05) * 1e6
        with torch.inference_mode():
            err = (comp.act(big) - expert.act(big)).abs().max().item()
        learner_c = make_policy("rmpfusion", ENV_ID, seed=0).compile()
        step_c = bc_step(learner_c, warmup=0)
        t0 = time.perf_counter()
        step_c()
        c_step = time.perf_counter() - t0
        t_step_c = median_time(step_c, repeats, min_time=0.1) * 1e3
        print("\ncompiled path (RMPPolicy.compile(), torch.compile dynamic=False)")
        print(
            f"expert, batch 10,000          {10_000 / t_c:14,.0f} states/s  "
            f"= {t_ref / t_c:.2f}x plain torch tree (eager); compile {c_big:.1f} s"
        )
        print(f"expert, one predict           {lat_c:14.1f} us        compile {c_one:.1f} s")
        print(f"rmpfusion BC step, batch 200  {t_step_c:14.2f} ms        compile {c_step:.1f} s")
        print(f"  max |compiled - eager| expert qdd at batch 10,000: {err:.2e} (float32)")

    if args.profile:
        from torch.profiler import ProfilerActivity, profile

        for label, fn in (
            ("one predict", lambda: expert.predict(one)),
            ("batch 10,000", batch_fn(expert)),
        ):
            with profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(10):
                    fn()
            print(f"\nprofile, expert {label}, float32 (10 calls, self CPU time):")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=15))


if __name__ == "__main__":
    main()
