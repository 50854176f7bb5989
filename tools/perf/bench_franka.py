"""Speed of the FrankaObstacle expert and learner against a hand-fused torch tree:
``python -m tools.perf.bench_franka``.

The reference is :func:`tests.franka_reference.reference_tree`: a plain fused torch RMPflow tree
of the same work (serial-chain kinematics of the 25 points with Jacobians and curvature, 24
finite-cylinder barriers, goal attractor, 14 joint-limit barriers, damper, identity metric,
Cholesky solve; no weights). Every figure is a ratio of variants timed in turns in one process
(:mod:`tools.perf.timing`), one torch thread, float32:

1. the expert at batch 10,000, eager ``act``: reference time over the policy's time;
2. one ``predict`` (numpy in, numpy out), eager and compiled: its time over the eager
   reference's for one state;
3. one ``rmpfusion`` behaviour-cloning step at batch 200 (``act`` -> MSE -> backward ->
   ``torch.optim.Adam``), eager and compiled, over the no-grad eager forward at batch 200.

Usage::

    python -m tools.perf.bench_franka [--repeats 7] [--no-compile]
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from tests.franka_reference import RefConstants, reference_tree
from tools.perf.bench_rmp import bc_step
from tools.perf.timing import interleaved_medians, ratio_line

ENV_ID = "rmp_envs/FrankaObstacle-v0"


def states(batch: int, seed: int = 0) -> dict[str, np.ndarray]:
    """Observations of ``batch`` env resets (goal, cylinder, start) with random joint speeds."""
    import gymnasium as gym

    import rmp_envs  # noqa: F401

    env = gym.make(ENV_ID)
    rng = np.random.default_rng(seed)
    resets = [env.reset(seed=seed * 1000 + i)[0] for i in range(min(batch, 50))]
    env.close()
    idx = rng.integers(0, len(resets), batch)
    obs = {k: np.stack([resets[i][k] for i in idx]) for k in ("q", "goal", "obstacles")}
    obs["qd"] = 0.3 * rng.standard_normal((batch, 7))
    return obs


def main(argv: list[str] | None = None) -> None:
    from policies import make_policy

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-compile", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    expert = make_policy("expert", ENV_ID)
    big, _ = expert.as_tensors(states(10_000))
    one = {k: v[0] for k, v in states(1, seed=1).items()}
    one_t, _ = expert.as_tensors(one)
    C = RefConstants(torch.float32)

    def ref(o):
        return reference_tree(o["q"], o["qd"], o["goal"], o["obstacles"][:, :1], C)

    with torch.no_grad():
        t = interleaved_medians(
            {"act": lambda: expert.act(big), "ref": lambda: ref(big)}, args.repeats, warmup=1
        )
        print(ratio_line("Franka expert batch 10,000, eager act", t["ref"] / t["act"], ">= 1.2"))
        fns = {"predict": lambda: expert.predict(one), "ref": lambda: ref(one_t)}
        if not args.no_compile:
            compiled = make_policy("expert", ENV_ID).compile()
            t0 = time.perf_counter()
            compiled.predict(one)
            print(f"compile expert one state: {time.perf_counter() - t0:.1f} s")
            fns["compiled"] = lambda: compiled.predict(one)
        t = interleaved_medians(fns, args.repeats, min_time=0.05)
        print(
            ratio_line(
                "Franka one predict, eager (time / reference)", t["predict"] / t["ref"], "<= 1.0"
            )
        )
        if "compiled" in t:
            print(
                ratio_line(
                    "Franka one predict, compiled (time / eager reference)",
                    t["compiled"] / t["ref"],
                    "<= 0.3",
                )
            )
    learner = make_policy("rmpfusion", ENV_ID, seed=0)
    data, _ = learner.as_tensors(states(2_000, seed=2))
    target = torch.randn(2_000, 7, generator=torch.Generator().manual_seed(0))
    b200 = {k: v[:200] for k, v in data.items()}

    def forward() -> None:
        with torch.no_grad():
            learner.act_eager(b200)

    opt = torch.optim.Adam(learner.parameters(), foreach=True)
    fns = {"step": bc_step(learner, data, target, opt, 200), "forward": forward}
    if not args.no_compile:
        lc = make_policy("rmpfusion", ENV_ID, seed=0).compile()
        fns["compiled"] = bc_step(
            lc, data, target, torch.optim.Adam(lc.parameters(), foreach=True), 200
        )
        t0 = time.perf_counter()
        fns["compiled"]()
        print(f"compile rmpfusion BC step: {time.perf_counter() - t0:.1f} s")
    t = interleaved_medians(fns, args.repeats)
    print(
        ratio_line(
            "Franka rmpfusion BC step batch 200, eager (time / no-grad forward)",
            t["step"] / t["forward"],
            "<= 2.5",
        )
    )
    if "compiled" in t:
        print(
            ratio_line(
                "Franka rmpfusion BC step batch 200, compiled (time / no-grad forward)",
                t["compiled"] / t["forward"],
                "<= 2.5",
            )
        )
    print(
        f"BC step: eager {t['step'] * 1e3:.2f} ms"
        + (f", compiled {t['compiled'] * 1e3:.2f} ms" if "compiled" in t else "")
    )


if __name__ == "__main__":
    main()
