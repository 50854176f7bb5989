"""The measuring helpers of ``tools/perf``: what their figures rest on."""

from __future__ import annotations

import mmap

import numpy as np
import torch

from policies import make_policy
from tests.point2d_reference import fused_expert
from tools.perf.bench_rmp import make_obs, predict_with
from tools.perf.count_ops import count
from tools.perf.timing import interleaved_medians


def test_predict_with_runs_predict_around_another_act():
    """The floor of the one-predict figure: the policy's own conversions and clip around the
    hand-fused math, with the policy itself left as it was."""
    pol = make_policy("expert", "rmp_envs/2d2level-v0")
    one = {k: v[0].numpy() for k, v in make_obs(1, seed=1).items()}
    a, _ = predict_with(pol, fused_expert())(one)
    np.testing.assert_allclose(a, pol.predict(one)[0], rtol=1e-5, atol=1e-5)
    assert a.dtype == np.float32 and a.shape == (2,)
    big = predict_with(pol, lambda t: torch.full((1, 2), 1e9))(one)[0]
    np.testing.assert_array_equal(big, pol.action_high)  # the same clip as predict
    assert not np.array_equal(pol.predict(one)[0], big)  # the policy keeps its own act


def test_count_ops_counts_operations_views_and_values():
    x = torch.ones(3, 5)
    c = count(lambda: (x * 2.0).view(15).sum())
    assert (c.ops, c.views, c.written) == (2, 1, 15 + 1)


def _touch_fresh_pages(size: int = 1 << 23) -> None:
    """Write one byte per page of a new anonymous mapping: every page is a minor fault."""
    with mmap.mmap(-1, size) as m:
        for i in range(0, size, mmap.PAGESIZE):
            m[i] = 1


def test_interleaved_medians_counts_the_page_faults_of_the_timed_calls():
    faults: dict[str, float] = {}
    t = interleaved_medians({"none": lambda: None, "fresh": _touch_fresh_pages}, 3, faults=faults)
    assert t.keys() == faults.keys() == {"none", "fresh"}
    assert faults["none"] < 1 <= faults["fresh"]
