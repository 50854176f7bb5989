"""Minari export: episodes, observations and actions round-trip; the env spec recovers the env."""

from __future__ import annotations

import importlib.util
import sys

import numpy as np
import pytest

from benchmarks.cli import main
from benchmarks.protocol.datasets import generate_dataset, load_dataset
from benchmarks.report.minari_export import dataset_id_for, export_minari, import_minari

needs_minari = pytest.mark.skipif(
    importlib.util.find_spec("minari") is None,
    reason='needs the minari extra: pip install "rmp-envs[minari]"',
)


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    generate_dataset("2d1level", "train", d, size="quick")
    return d


@needs_minari
def test_round_trip_episodes_observations_actions_and_env(tmp_path, data_dir, monkeypatch):
    import minari

    did = export_minari("2d1level", data_dir, "train", minari_root=tmp_path)
    assert did == "rmp_envs/2d1level/expert-v0"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path))
    md = minari.load_dataset(did)
    ours = load_dataset("2d1level", "train", data_dir)
    a = ours.arrays
    n_ep = len(ours.episodes()["q0"])
    assert md.total_episodes == n_ep == 40 and md.total_steps == len(ours)
    for i, e in enumerate(md.iterate_episodes()):
        rows = np.flatnonzero(a["episode"] == i)
        assert e.id == i and len(e.actions) == len(rows)
        np.testing.assert_array_equal(e.actions, a["action"][rows])  # float64, bit for bit
        for k in ("q", "qd", "goal", "obstacles"):
            assert e.observations[k].shape[0] == len(rows) + 1
            np.testing.assert_array_equal(e.observations[k][:-1], a[k][rows])
        np.testing.assert_array_equal(e.infos["step"][:-1], a["step"][rows])
        assert e.terminations[-1] and not e.terminations[:-1].any() and not e.truncations.any()
    env = md.recover_environment()
    assert env.spec.id == "rmp_envs/2d1level-v0" and env.spec.max_episode_steps == 4000
    assert type(env.unwrapped).__name__ == "Point2D1LevelEnv"

    # replaying episode 0 in the env from its options: same terminal state and return
    e0 = md[0]
    ep = ours.episodes()
    obs, _ = env.reset(
        options={
            "goal": ep["goal"][0],
            "obstacles": ep["obstacles"][0],
            "q": ep["q0"][0],
            "qd": ep["qd0"][0],
        }
    )
    expert, ret, steps = env.unwrapped.expert(), 0.0, 0
    while True:
        act, _ = expert.predict(obs)
        obs, r, term, trunc, info = env.step(act)
        ret, steps = ret + r, steps + 1
        if term or trunc:
            break
    assert info["is_success"] and steps == e0.infos["step"][-1]
    np.testing.assert_allclose(obs["q"], e0.observations["q"][-1], atol=1e-6)
    assert e0.rewards.sum() == pytest.approx(ret, abs=1e-5)
    env.close()


@needs_minari
def test_cli_exports_test_split_and_reports_missing(tmp_path, data_dir, capsys):
    generate_dataset("2d1level", "test", data_dir, size="quick")
    code = main(
        [
            "data",
            "export-minari",
            "--env",
            "2d1level",
            "2d2level",
            "--data-dir",
            str(data_dir),
            "--split",
            "test",
            "--minari-root",
            str(tmp_path),
        ]
    )
    out = capsys.readouterr().out
    assert code == 1  # 2d2level has no dataset here
    assert "2d1level test: -> rmp_envs/2d1level/expert-test-v0" in out
    assert "2d2level test: FAILED FileNotFoundError" in out
    assert (tmp_path / "rmp_envs" / "2d1level" / "expert-test-v0").is_dir()
    assert dataset_id_for("rmp_envs/2d2level-v0", "train") == "rmp_envs/2d2level/expert-v0"


def test_missing_minari_gives_an_actionable_import_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "minari", None)
    with pytest.raises(ImportError, match=r'pip install "rmp-envs\[minari\]"'):
        import_minari()
