"""Speed of the 2d2level RMP trees against a plain hand-written torch tree:
``python -m tools.perf.bench_rmp``.

Every figure is a ratio of variants timed in turns in one process (:mod:`tools.perf.timing`),
one torch thread, float32:

1. the expert at batch 10,000, eager ``act`` and ``evaluate`` (inference mode), as the speed of
   the reference :func:`tests.point2d_reference.plain_tree` (a batched torch RMPflow tree of the
   same shape, written inline: attractor, two obstacle barriers, closed-form 2x2 solve, no
   weights) over the policy's time;
2. the same with the compiled ``act`` (:meth:`policies.rmp_policy.RMPPolicy.compile`);
3. one ``predict`` (numpy in, numpy out) over the reference for one state;
4. one behaviour-cloning step of ``rmpfusion`` at batch 200 (``act`` -> MSE -> backward ->
   ``torch.optim.RMSprop``), eager and compiled, over the no-grad eager forward at batch 200.

Beside 1 and 3 it prints, without a target, the hand-fused expert
(:func:`tests.point2d_reference.fused_expert`: the expert's own math written inline on ``(B,)``
columns) against the same reference: how fast this math runs in eager torch when nothing but the
arithmetic is left. For 3 it is timed inside ``predict``'s own conversions and clip (the policy's
``predict`` with the hand-fused math as its ``act``): figure 3 for the hand-written math. Beside
1 it prints the minor page faults per timed call of each variant: the fresh pages that the
allocator took from the system, which an eager call at this batch pays for on top of its
arithmetic (``docs/design/core-layout.md``).

Usage::

    python -m tools.perf.bench_rmp [--repeats 9] [--no-compile] [--batch-variants ...]
"""

from __future__ import annotations

import argparse
import copy
import time

import torch

from tests.point2d_reference import fused_expert, plain_tree
from tools.perf.timing import interleaved_medians, ratio_line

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


BATCH_FIGURES = {
    "act": ("2d2level expert batch 10,000, eager act", ">= 1.0"),
    "evaluate": ("2d2level expert batch 10,000, eager evaluate", ">= 1.0"),
    "hand-fused": ("2d2level hand-fused expert batch 10,000", None),
}
"""Batch-10,000 variant -> (figure, target) of its printed line."""


def bc_step(learner, data: dict[str, torch.Tensor], target: torch.Tensor, optimizer, batch: int):
    """One BC step as :class:`benchmarks.algorithms.bc.Fitter` takes it, as a closure."""
    g = torch.Generator().manual_seed(0)
    n = target.shape[0]

    def step() -> None:
        idx = torch.randint(0, n, (batch,), generator=g)
        pred = learner.act({k: v.index_select(0, idx) for k, v in data.items()})
        loss = ((pred - target.index_select(0, idx)) ** 2).mean()
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()

    return step


def predict_with(policy, act):
    """``policy.predict`` with ``act`` in place of the policy's own: the same conversions in and
    out, the same finiteness check and clip, around other math."""
    p = copy.copy(policy)  # shares the modules; only the copy's act is replaced
    p.act = act
    return p.predict


def main(argv: list[str] | None = None) -> None:
    from policies import make_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=9)
    ap.add_argument("--no-compile", action="store_true")
    ap.add_argument(
        "--batch-variants",
        nargs="+",
        choices=tuple(BATCH_FIGURES),
        default=tuple(BATCH_FIGURES),
        help="the batch-10,000 variants timed against the plain tree (all by default; the "
        "hand-fused expert alone shows the allocator's state in a process the policy never ran in)",
    )
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    compile_ = not args.no_compile
    expert = make_policy("expert", ENV_ID)
    plain, fused = plain_tree(), fused_expert()
    big, one_t = make_obs(10_000), make_obs(1, seed=1)
    one = {k: v[0].numpy() for k, v in one_t.items()}
    batch_fns = {
        "act": lambda: expert.act(big),
        "evaluate": lambda: expert.evaluate(big),
        "hand-fused": lambda: fused(big),
    }
    with torch.inference_mode():
        faults: dict[str, float] = {}
        t = interleaved_medians(
            {**{k: batch_fns[k] for k in args.batch_variants}, "plain": lambda: plain(big)},
            args.repeats,
            faults=faults,
        )
        for k in args.batch_variants:
            figure, target = BATCH_FIGURES[k]
            print(ratio_line(figure, t["plain"] / t[k], target))
        print(
            "page faults per timed call at batch 10,000: "
            + ", ".join(f"{k} {v:.0f}" for k, v in faults.items())
        )
        fused_predict = predict_with(expert, fused)
        t = interleaved_medians(
            {
                "predict": lambda: expert.predict(one),
                "fused_predict": lambda: fused_predict(one),
                "fused": lambda: fused(one_t),
                "plain": lambda: plain(one_t),
            },
            args.repeats,
            min_time=0.05,
        )
        print(
            ratio_line(
                "2d2level one predict, eager (time / plain tree)",
                t["predict"] / t["plain"],
                "<= 1.5",
            )
        )
        print(
            ratio_line(
                "2d2level hand-fused expert one predict (time / plain tree)",
                t["fused_predict"] / t["plain"],
                None,
            )
        )
        print(
            ratio_line(
                "2d2level hand-fused expert one state (time / plain tree)",
                t["fused"] / t["plain"],
                None,
            )
        )
    learner = make_policy("rmpfusion", ENV_ID, seed=0)
    data, target = make_obs(2_000, seed=2), torch.randn(2_000, 2, generator=torch.Generator())
    b200 = make_obs(200, seed=3)

    def forward() -> None:
        with torch.no_grad():
            learner.act_eager(b200)

    fns = {
        "step": bc_step(
            learner, data, target, torch.optim.RMSprop(learner.parameters(), foreach=True), 200
        ),
        "forward": forward,
    }
    if compile_:
        expert.compile()
        t0 = time.perf_counter()
        with torch.inference_mode():
            expert.act(big)
        print(f"compile expert batch 10,000: {time.perf_counter() - t0:.1f} s")
        with torch.inference_mode():
            t = interleaved_medians(
                {"act": lambda: expert.act(big), "plain": lambda: plain(big)}, args.repeats
            )
        print(
            ratio_line(
                "2d2level expert batch 10,000, compiled act", t["plain"] / t["act"], ">= 1.5"
            )
        )
        compiled = make_policy("rmpfusion", ENV_ID, seed=0).compile()
        opt = torch.optim.RMSprop(compiled.parameters(), foreach=True)
        fns["compiled_step"] = bc_step(compiled, data, target, opt, 200)
        t0 = time.perf_counter()
        fns["compiled_step"]()
        print(f"compile rmpfusion BC step: {time.perf_counter() - t0:.1f} s")
    t = interleaved_medians(fns, args.repeats)
    print(
        ratio_line(
            "rmpfusion BC step batch 200, eager (time / no-grad forward)",
            t["step"] / t["forward"],
            "<= 2.5",
        )
    )
    if compile_:
        print(
            ratio_line(
                "rmpfusion BC step batch 200, compiled (time / no-grad forward)",
                t["compiled_step"] / t["forward"],
                "<= 2.5",
            )
        )
    print(
        f"BC step: eager {t['step'] * 1e3:.2f} ms"
        + (f", compiled {t['compiled_step'] * 1e3:.2f} ms" if compile_ else "")
    )


if __name__ == "__main__":
    main()
