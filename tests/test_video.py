"""Tests of ``rmp-bench video`` (benchmarks.report.video) and the frame renderers (rmp_envs.frames)."""

from __future__ import annotations

import math
import os
import re
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

import rmp_envs  # noqa: F401  (registers the envs)
from benchmarks.cli import main
from benchmarks.protocol.datasets import load_dataset
from benchmarks.report.video import (
    BEST_FINETUNED,
    Panel,
    UnknownPolicyError,
    VideoConfig,
    best_finetuned,
    frame_schedule,
    record_panels,
    render_video,
    resolve_panels,
    write_video,
)
from policies import make_policy
from rmp_envs.frames import frame_renderer
from rmp_envs.render2d import PlaneFrameRenderer
from rmp_envs.rollout import rollout

iio = pytest.importorskip("imageio.v3", reason="the video extra (imageio) is not installed")

DATA = Path(__file__).resolve().parents[1] / "data"
ENV = "rmp_envs/2d1level-v0"


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture
def out(tmp_path):
    """A results directory with fresh (untrained) rmpfusion and mlp cells of 2d1level, seed 0."""
    for method in ("rmpfusion", "mlp"):
        make_policy(method, ENV, seed=0).save(
            tmp_path / "cells" / f"2d1level__{method}__s0__test" / "policy.pt"
        )
    return tmp_path


def _episode(env=ENV, task=0):
    ep = load_dataset(env, "test", DATA).episodes()
    return {k: v[task : task + 1] for k, v in ep.items()}


# --------------------------------------------------------------------------------------------------
# frame schedule and composition


def test_frame_schedule_freezes_finished_panels():
    times, index = frame_schedule([10, 25], dt=0.01, fps=10, speed=1.0, hold_seconds=0.5)
    # T = 0.25 s: ceil(2.5) + 1 = 4 played frames (0, 0.1, 0.2, 0.25 s) and 5 held ones
    np.testing.assert_allclose(times, [0, 0.1, 0.2, 0.25, 0.25, 0.25, 0.25, 0.25, 0.25])
    np.testing.assert_array_equal(index[:, 0], [0, 10, 10, 10, 10, 10, 10, 10, 10])
    np.testing.assert_array_equal(index[:, 1], [0, 10, 20, 25, 25, 25, 25, 25, 25])
    times, index = frame_schedule([30], dt=0.01, fps=10, speed=2.0)
    np.testing.assert_allclose(times, [0.0, 0.2, 0.3])  # 2 simulated s per video s
    np.testing.assert_array_equal(index[:, 0], [0, 20, 30])


def test_tiny_2d_video_frames_count_shape_and_pixels(out):
    panels = resolve_panels(ENV, out, 0, ["expert", "rmpfusion", "mlp"])
    assert [p.label for p in panels] == ["expert", "rmpfusion", "mlp"]
    one = _episode()
    kw = {"fps": 10, "speed": 1.0, "size": 64, "max_steps": 30, "hold_seconds": 0.2}
    frames, rollouts = render_video(ENV, panels, one, **kw)
    lengths = [int(r.length[0]) for r in rollouts]
    n = math.ceil(max(lengths) * 0.01 * 10 - 1e-9) + 1 + 2
    assert frames.shape == (n, 64, 3 * 64, 3) and frames.dtype == np.uint8
    assert max(lengths) <= 30
    # without annotations every panel is exactly the renderer's frame of its scheduled state
    raw, _ = render_video(ENV, panels, one, annotate=False, **kw)
    _, index = frame_schedule(lengths, 0.01, 10, 1.0, 0.2)
    r = PlaneFrameRenderer(one["goal"][0], one["obstacles"][0], width=64, height=64)
    for f in (0, n // 2, n - 1):
        for p, ro in enumerate(rollouts):
            t = int(index[f, p])
            want = r.frame(ro.q[0, t], trail=ro.q[0, : t + 1])
            np.testing.assert_array_equal(raw[f, :, 64 * p : 64 * (p + 1)], want)
    # annotations only add labels: the raw and the labelled frames differ, in the same shape
    assert raw.shape == frames.shape and not np.array_equal(raw, frames)


def test_plane_frames_are_the_env_render():
    """A frame of a recorded state equals what the env itself renders after the same steps."""
    one = _episode(task=1)
    expert = make_policy("expert", ENV)
    r = rollout(expert, ENV, one, max_steps=40, action_bounds="clip")
    env = gym.make(ENV, render_mode="rgb_array")
    obs, _ = env.reset(
        options={k: one[k][0] for k in ("goal", "obstacles")}
        | {"q": one["q0"][0], "qd": one["qd0"][0]}
    )
    positions = [obs["q"].copy()]
    for t in range(int(r.length[0])):
        obs, *_ = env.step(r.action[0, t].astype(np.float32))
        positions.append(obs["q"].copy())
    positions = np.array(positions)
    np.testing.assert_allclose(positions, r.q[0, : len(positions)], atol=1e-6)
    renderer = frame_renderer(ENV, one["goal"][0], one["obstacles"][0], width=400, height=400)
    np.testing.assert_array_equal(env.render(), renderer.frame(positions[-1], trail=positions))
    env.close()


def test_recorded_trajectory_is_the_engine_rollout(out):
    one = _episode(task=2)
    path = out / "cells" / "2d1level__rmpfusion__s0__test" / "policy.pt"
    panels = resolve_panels(ENV, out, 0, ["mlp", "expert", str(path)])
    assert [(p.label, p.source) for p in panels] == [
        ("mlp", str(out / "cells" / "2d1level__mlp__s0__test" / "policy.pt")),
        ("expert", "built"),
        ("rmpfusion", str(path)),  # a file's label: the method of its cell directory
    ]
    recorded = record_panels(panels, ENV, one, max_steps=25)
    for p, rec in zip(panels, recorded, strict=True):
        ref = rollout(p.policy, ENV, one, max_steps=25, action_bounds="clip")
        for k in ("q", "qd", "action", "length", "success", "collision"):
            np.testing.assert_array_equal(getattr(rec, k), getattr(ref, k), err_msg=k)


# --------------------------------------------------------------------------------------------------
# Franka frames (MuJoCo)


def _has_gl() -> bool:
    probe = (
        "import mujoco\n"
        "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody/></mujoco>')\n"
        "r = mujoco.Renderer(m, 8, 8); r.update_scene(mujoco.MjData(m)); r.render()\n"
    )
    try:
        res = subprocess.run(
            [sys.executable, "-c", probe], capture_output=True, timeout=60, env=os.environ.copy()
        )
    except (OSError, subprocess.TimeoutExpired):
        return False
    return res.returncode == 0


@pytest.mark.mujoco
def test_franka_frame_of_a_recorded_state_is_deterministic():
    pytest.importorskip("mujoco")
    if not _has_gl():
        pytest.skip("no OpenGL context (set MUJOCO_GL=egl or osmesa)")
    from rmp_envs.franka.env import FrankaObstacleEnv
    from rmp_envs.franka.render import FrankaFrameRenderer

    test = load_dataset("rmp_envs/FrankaObstacle-v0", "test", DATA)
    obs = test.observations()
    goal, obstacles = obs["goal"][40], obs["obstacles"][40]
    qa, qb = obs["q"][10], obs["q"][40]
    kw = {"width": 128, "height": 96, "goal_radius": None}
    with FrankaFrameRenderer(goal, obstacles, **kw) as r:
        fa = r.frame(qa)
        fb = r.frame(qb)
        trailed = r.frame(qb, trail=[[0.5, 0.0, 0.5], [0.3, 0.1, 0.4]])  # in free space
    with FrankaFrameRenderer(goal, obstacles, **kw) as fresh:
        np.testing.assert_array_equal(fresh.frame(qb), fb)  # no memory of earlier frames
    assert fb.shape == (96, 128, 3) and not np.array_equal(fa, fb)
    assert not np.array_equal(trailed, fb)  # the trail is drawn
    env = FrankaObstacleEnv(render_mode="rgb_array", width=128, height=96)
    env.reset(options={"q": qb, "qd": np.zeros(7), "goal": goal, "obstacles": obstacles})
    np.testing.assert_array_equal(env.render(), fb)  # exactly the env's own picture
    env.close()


@pytest.mark.mujoco
def test_franka_renderer_rejects_bad_input():
    pytest.importorskip("mujoco")
    from rmp_envs.franka.render import FrankaFrameRenderer

    obstacles = np.array([[0.45, 0.2, 0.07, 0.4]])
    with pytest.raises(ValueError, match=re.escape("frame size 800x320 px must be positive")):
        FrankaFrameRenderer(np.zeros(3), obstacles, width=800)
    with pytest.raises(ValueError, match=re.escape("obstacles must have shape (K, 4)")):
        FrankaFrameRenderer(np.zeros(3), np.zeros((1, 3)))
    r = FrankaFrameRenderer(np.array([0.5, 0.3, 0.2]), obstacles)
    with pytest.raises(ValueError, match=re.escape("q must be 7 finite joint angles (rad), got")):
        r.frame(np.full(7, np.nan))


@pytest.mark.mujoco
def test_franka_renderer_without_opengl_says_what_to_set(monkeypatch):
    mujoco = pytest.importorskip("mujoco")
    from rmp_envs.frames import RenderError
    from rmp_envs.franka import render

    def no_context(*args, **kwargs):
        raise mujoco.FatalError("an OpenGL platform library has not been loaded")

    monkeypatch.setattr(render.mujoco, "Renderer", no_context)
    r = render.FrankaFrameRenderer(np.array([0.5, 0.3, 0.2]), np.array([[0.45, 0.2, 0.07, 0.4]]))
    with pytest.raises(RenderError) as err:
        r.frame(np.zeros(7))
    assert str(err.value) == (
        "MuJoCo could not create an OpenGL context (an OpenGL platform library has not been "
        "loaded); on a machine without a display set MUJOCO_GL=egl (GPU or Mesa EGL) or "
        "MUJOCO_GL=osmesa"
    )


# --------------------------------------------------------------------------------------------------
# panels: errors and the best fine-tuned learner


def test_missing_checkpoint_and_unknown_policy_errors(tmp_path, out):
    with pytest.raises(FileNotFoundError) as err:
        resolve_panels(ENV, tmp_path / "empty", 0, ["mlp"])
    e = tmp_path / "empty"
    assert str(err.value) == (
        f"no BC checkpoint of mlp seed 0 for 2d1level: looked for "
        f"{e}/cells/2d1level__mlp__s0__*/policy.pt; run `rmp-bench run --env 2d1level --method "
        f"mlp --seeds 0 --out {e}` first, pass the --out of an earlier run or the path of a policy "
        "file"
    )
    with pytest.raises(FileNotFoundError) as err:
        resolve_panels(ENV, out, 1, ["rmpfusion+ppo"])
    assert str(err.value) == (
        f"no policy file of rmpfusion+ppo seed 1 for 2d1level: looked for "
        f"{out}/finetune/2d1level__rmpfusion+ppo__s1/policy.pt and "
        f"{out}/cells/2d1level__rmpfusion+ppo__s1__*/policy.pt; fine-tune it first or pass the "
        "path of its policy file"
    )
    with pytest.raises(
        UnknownPolicyError,
        match=re.escape(
            "unknown policy 'no-such-method' for --policies: give a registered method name, "
            "'best-finetuned', a fine-tuned row name (<method>+ppo, <method>+dagger) or the path of "
            "a policy file (unknown method 'no-such-method'"
        ),
    ):
        resolve_panels(ENV, out, 0, ["no-such-method"])
    with pytest.raises(
        FileNotFoundError, match=re.escape(f"{tmp_path}/gone.pt: no such policy file")
    ):
        resolve_panels(ENV, out, 0, [str(tmp_path / "gone.pt")])
    other = tmp_path / "other.pt"
    make_policy("mlp", "rmp_envs/2d2level-v0", seed=0).save(other)
    with pytest.raises(ValueError) as err:
        resolve_panels(ENV, out, 0, [str(other)])
    assert str(err.value) == (
        f"{other}: the policy is for rmp_envs/2d2level-v0, not {ENV}; pick a file of {ENV}"
    )
    garbage = tmp_path / "garbage.pt"
    torch.save({"weights": [1, 2]}, garbage)
    with pytest.raises(ValueError, match=re.escape(f"{garbage}: not a policy file of rmp-envs")):
        resolve_panels(ENV, out, 0, [str(garbage)])


def test_cli_errors_are_one_line(tmp_path, out, capsys):
    assert main(["video", "--out", str(out), "--env", "2d1level", "--policies", "nope"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "rmp-bench video: error: unknown policy 'nope' for --policies"
    )
    assert (
        main(["video", "--out", str(tmp_path / "x"), "--env", "2d1level", "--data-dir", str(DATA)])
        == 1
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(
        "rmp-bench video: error: no BC checkpoint of rmpfusion seed 0 for 2d1level"
    )
    assert main(["video", "--out", str(out), "--size", "63"]) == 1
    assert capsys.readouterr().err.strip() == (
        "rmp-bench video: error: --size must be an even number of pixels in 64..480, got 63"
    )


def test_best_finetuned_ranks_success_then_return_then_online_loss(tmp_path):
    def save(name, where="finetune"):
        d = tmp_path / where / (f"2d1level__{name}__s0" + ("__ab" if where == "cells" else ""))
        make_policy("mlp", ENV, seed=0).save(d / "policy.pt")
        return d / "policy.pt"

    rows = [
        {
            "env": "2d1level",
            "method": "rmpfusion+ppo",
            "seed": 0,
            "success_rate": 0.9,
            "return_after": 9.0,
            "online_loss": 0.1,
        },
        {
            "env": "2d1level",
            "method": "mlp+ppo",
            "seed": 0,
            "success_rate": 0.9,
            "return_after": 8.0,
            "online_loss": 0.01,
        },
        {
            "env": "2d1level",
            "method": "mlp+dagger",
            "seed": 0,
            "success_rate": 1.0,
            "return_after": float("nan"),
            "online_loss": 0.5,
        },
        {
            "env": "2d1level",
            "method": "rmpfusion+dagger",
            "seed": 0,
            "success_rate": 1.0,
            "return_after": float("nan"),
            "online_loss": 0.2,
        },
        {"env": "2d1level", "method": "rmpfusion+ppo", "seed": 1, "success_rate": 1.0},
        {
            "env": "2d1level",
            "method": "mlp+ppo",
            "seed": 0,
            "env_kwargs": "n_obstacles=2",
            "success_rate": 1.0,
        },
        {"env": "2d1level", "method": "rmpfusion", "seed": 0, "success_rate": 1.0},
        {"env": "2d2level", "method": "mlp+ppo", "seed": 0, "success_rate": 1.0},
    ]
    assert best_finetuned(rows, tmp_path, "2d1level", 0) is None  # no policy files yet
    mlp_ppo = save("mlp+ppo")
    assert best_finetuned(rows, tmp_path, "2d1level", 0) == ("mlp+ppo", mlp_ppo)
    rmp_ppo = save("rmpfusion+ppo")
    assert best_finetuned(rows, tmp_path, "2d1level", 0) == ("rmpfusion+ppo", rmp_ppo)  # return
    dagger = save("mlp+dagger", where="cells")
    assert best_finetuned(rows, tmp_path, "2d1level", 0) == ("mlp+dagger", dagger)  # success
    rmp_dagger = save("rmpfusion+dagger", where="cells")
    assert best_finetuned(rows, tmp_path, "2d1level", 0) == ("rmpfusion+dagger", rmp_dagger)


def test_cli_writes_gif_and_says_when_no_finetuned_panel(out, capsys):
    code = main(
        [
            "video",
            "--out",
            str(out),
            "--env",
            "2d1level",
            "--data-dir",
            str(DATA),
            "--size",
            "64",
            "--max-seconds",
            "0.2",
            "--fps",
            "10",
            "--hold-seconds",
            "0",
        ]
    )
    assert code == 0
    stdout = capsys.readouterr().out
    assert "2d1level: no fine-tuned learner of seed 0 with a policy file" in stdout
    assert "its panel is left out" in stdout
    path = out / "videos" / "2d1level__task0__s0.gif"
    frames = iio.imread(path)
    # 3 panels (expert, rmpfusion, mlp); identical consecutive frames may be merged by the GIF
    assert frames.shape[1:] == (64, 3 * 64, 3) and 1 <= len(frames) <= 3
    assert f"{path}: 3 frames 192x64 px" in stdout


def test_cli_best_finetuned_panel_from_the_leaderboard(out, capsys):
    from benchmarks.report.leaderboard import write_leaderboard

    make_policy("rmpfusion", ENV, seed=0).save(
        out / "finetune" / "2d1level__rmpfusion+ppo__s0" / "policy.pt"
    )
    write_leaderboard(
        [{"env": "2d1level", "method": "rmpfusion+ppo", "seed": 0, "success_rate": 1.0}],
        out / "leaderboard.csv",
    )
    panels = resolve_panels(ENV, out, 0, None)
    assert [p.label for p in panels] == ["expert", "rmpfusion", "mlp", "rmpfusion+ppo"]
    assert panels[-1].source == str(out / "finetune" / "2d1level__rmpfusion+ppo__s0" / "policy.pt")
    assert isinstance(panels[0], Panel) and BEST_FINETUNED not in [p.label for p in panels]


# --------------------------------------------------------------------------------------------------
# writing


def _blocks(n=4, h=32, w=48):
    frames = np.zeros((n, h, w, 3), np.uint8)
    for i in range(n):
        frames[i, :, : (i + 1) * w // n] = (200, 40 + 40 * i, 30)
        frames[i, h // 2 :, :, 2] = 220
    return frames


def test_gif_reads_back_exactly(tmp_path):
    frames = _blocks()
    path = write_video(tmp_path / "v.gif", frames, fps=10)
    np.testing.assert_array_equal(iio.imread(path), frames)
    assert not list(tmp_path.glob(".*tmp"))  # written atomically: no temporary file left


def test_mp4_reads_back(tmp_path):
    pytest.importorskip("imageio_ffmpeg", reason="MP4 needs imageio-ffmpeg (the video extra)")
    frames = _blocks(n=6, h=64, w=96)
    path = write_video(tmp_path / "v.mp4", frames, fps=10)
    back = iio.imread(path, plugin="FFMPEG")
    assert back.shape == frames.shape
    assert np.abs(back.astype(float) - frames).mean() < 8.0  # H.264 is lossy


def test_write_video_errors(tmp_path, monkeypatch):
    with pytest.raises(ValueError, match=re.escape("video format '.avi' is not supported")):
        write_video(tmp_path / "v.avi", _blocks(), fps=10)
    with pytest.raises(ValueError, match=re.escape("frames must be (F, H, W, 3) uint8")):
        write_video(tmp_path / "v.gif", _blocks().astype(np.float32), fps=10)
    monkeypatch.setitem(sys.modules, "imageio_ffmpeg", None)
    with pytest.raises(ImportError) as err:
        write_video(tmp_path / "v.mp4", _blocks(), fps=10)
    assert str(err.value) == (
        'MP4 videos need imageio-ffmpeg: pip install "rmp-envs[video]" (or write GIFs: --format gif)'
    )


def test_config_checks():
    VideoConfig().check()
    with pytest.raises(ValueError, match=re.escape("--fps must be in 1..60, got 0.0")):
        VideoConfig(fps=0.0).check()
    with pytest.raises(ValueError, match=re.escape("--speed must be > 0")):
        VideoConfig(speed=-1.0).check()
