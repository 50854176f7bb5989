"""Policy files are data, never code: every loader refuses a crafted pickle before any of it runs.

Loaders: ``load_policy`` (any class), ``read_policy_file``, the SB3 loaders
(``base_policy_kwargs``, ``from_bc_checkpoint``, ``RMPActorCriticPolicy(bc_checkpoint=...)``) and the
generalisation loader ``benchmarks.pipeline.generalize.load_for_obstacles``.
"""

from __future__ import annotations

import builtins
import json
import pickle
import re
from pathlib import Path

import numpy as np
import pytest
import torch

from policies import make_policy
from policies.base import FORMAT, FORMAT_VERSION, VALID_FILE, CheckpointError
from policies.files import load_policy, read_policy_file
from policies.mlp import MLPPolicy

torch.set_num_threads(1)
ROOT = Path(__file__).resolve().parents[1]
ENV = "rmp_envs/2d1level-v0"


class _WritesMarker:
    """Unpickling this calls ``exec`` (a __reduce__ side effect) which creates ``path``."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (builtins.exec, (f"open({str(self.path)!r}, 'w').close()",))


def _obs(n: int = 3, seed: int = 0) -> dict[str, np.ndarray]:
    from rmp_envs import point2d as P

    rng = np.random.default_rng(seed)
    scenes = [P.sample_scene(rng, 1) for _ in range(n)]
    starts = [P.sample_initial_state(rng, s) for s in scenes]
    return {
        "q": np.array([s[0] for s in starts]),
        "qd": np.array([s[1] for s in starts]),
        "goal": np.array([s["goal"] for s in scenes]),
        "obstacles": np.array([s["obstacles"] for s in scenes]),
    }


@pytest.fixture
def crafted(tmp_path):
    """Two malicious files (a torch.save zip and a raw pickle) and the marker they would create."""
    marker = tmp_path / "marker"
    zip_file = tmp_path / "evil.pt"
    torch.save(
        {"format": FORMAT, "version": FORMAT_VERSION, "header": _WritesMarker(marker)}, zip_file
    )
    raw_file = tmp_path / "evil_raw.pt"
    raw_file.write_bytes(pickle.dumps({"format": 1, "state_dict": _WritesMarker(marker)}))
    return marker, [zip_file, raw_file]


def test_crafted_payload_is_live(tmp_path, crafted):
    """The crafted files really execute code when unpickled (so the refusals below mean something)."""
    marker, (_, raw_file) = crafted
    pickle.loads(raw_file.read_bytes())  # what the old loader (weights_only=False) did
    assert marker.exists()


REFUSED = re.escape("not a policy file of rmp-envs (the restricted loader refused it: ")


def _loaders():
    def sb3_kwargs(p):
        from policies.sb3 import base_policy_kwargs

        return base_policy_kwargs(p)

    def sb3_ppo(p):
        import gymnasium as gym

        import rmp_envs  # noqa: F401
        from policies.sb3 import from_bc_checkpoint

        return from_bc_checkpoint(p, gym.make(ENV), n_steps=64, batch_size=32)

    def sb3_policy_kwargs(p):
        import gymnasium as gym
        from stable_baselines3 import PPO

        import rmp_envs  # noqa: F401
        from policies.sb3 import RMPActorCriticPolicy

        return PPO(
            RMPActorCriticPolicy,
            gym.make(ENV),
            policy_kwargs={"bc_checkpoint": str(p)},
            n_steps=64,
            batch_size=32,
        )

    def generalize(p):
        from benchmarks.pipeline.generalize import load_for_obstacles

        return load_for_obstacles(p, 2)

    return {
        "load_policy": load_policy,
        "load_policy(MLPPolicy)": lambda p: load_policy(p, MLPPolicy),
        "read_policy_file": read_policy_file,
        "sb3.base_policy_kwargs": sb3_kwargs,
        "sb3.from_bc_checkpoint": sb3_ppo,
        "sb3.RMPActorCriticPolicy(bc_checkpoint)": sb3_policy_kwargs,
        "generalize.load_for_obstacles": generalize,
    }


@pytest.mark.parametrize("loader", list(_loaders()))
def test_every_loader_refuses_a_crafted_pickle_without_running_it(crafted, loader):
    if loader.startswith("sb3"):
        pytest.importorskip("stable_baselines3")
    if loader.startswith("generalize"):
        pytest.importorskip("mujoco")
    marker, files = crafted
    load = _loaders()[loader]
    for f in files:
        with pytest.raises(CheckpointError) as info:
            load(f)
        msg = str(info.value)
        assert msg.startswith(f"{f}: not a policy file of rmp-envs"), msg
        assert re.search(REFUSED, msg), msg
        assert "it is not a torch.save file of tensors and plain containers (" in msg
        assert msg.endswith(VALID_FILE)
        assert "weights_only=False" not in msg  # no advice to unpickle it
        assert not marker.exists(), f"{loader} ran code from {f.name}"


def test_the_package_never_unpickles():
    """No ``weights_only=False``, ``pickle.load(s)`` or ``allow_pickle=True`` in the packages."""
    hits = []
    for pkg in ("policies", "rmp_envs", "benchmarks"):
        for path in sorted((ROOT / pkg).rglob("*.py")):
            text = path.read_text()
            for bad in ("weights_only=False", "pickle.load", "allow_pickle=True"):
                if bad in text:
                    hits.append(f"{path.relative_to(ROOT)}: {bad}")
            # every torch.load of the packages passes weights_only=True
            for m in re.finditer(r"torch\.load\(([^()]|\([^()]*\))*\)", text):
                if "weights_only=True" not in m.group(0):
                    hits.append(f"{path.relative_to(ROOT)}: {m.group(0)}")
    assert hits == []


# ----------------------------------------------------------------------------------------------
# The file format
# ----------------------------------------------------------------------------------------------


def test_file_is_tensors_plus_json_header(tmp_path):
    pol = make_policy("mlp", ENV, seed=2).double()
    pol.save(tmp_path / "p.pt")
    raw = torch.load(tmp_path / "p.pt", weights_only=True)
    assert set(raw) == {"format", "version", "header", "state_dict"}
    assert raw["format"] == "rmp-envs-policy" and raw["version"] == 2
    header = json.loads(raw["header"])
    assert header == {
        "name": "mlp",
        "env_id": ENV,
        "config": {"seed": 2, "preset": "v3"},
        "dtype": "float64",
        "action_low": [-100.0, -100.0],
        "action_high": [100.0, 100.0],
    }
    assert set(raw["state_dict"]) == set(pol.state_dict())
    assert all(v.dtype == torch.float64 for v in raw["state_dict"].values())
    back = load_policy(tmp_path / "p.pt")
    assert back.dtype == torch.float64 and isinstance(back, MLPPolicy)
    np.testing.assert_array_equal(back.predict(_obs())[0], pol.predict(_obs())[0])
    assert not (tmp_path / "p.pt.tmp").exists()


def _write(path: Path, header: dict | str | None = None, state_dict=None, **top) -> Path:
    pol = make_policy("mlp", ENV, seed=0)
    h = pol.header() if header is None else header
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "header": h if isinstance(h, str) else json.dumps(h),
        "state_dict": pol.state_dict() if state_dict is None else state_dict,
    }
    payload.update(top)
    torch.save(payload, path)
    return path


def _header(**changes) -> dict:
    h = make_policy("mlp", ENV, seed=0).header()
    h.update(changes)
    return h


def test_not_ours_messages(tmp_path):
    p = tmp_path / "x.pt"
    torch.save(make_policy("mlp", ENV).state_dict(), p)
    with pytest.raises(CheckpointError) as info:
        load_policy(p)
    assert str(info.value) == (
        f"{p}: not a policy file of rmp-envs (it is a bare state dict of 14 tensors (e.g. a "
        "training snapshot or another library's weights) without the header that says which "
        f"policy it is); {VALID_FILE}"
    )
    torch.save([1, 2], p)
    with pytest.raises(CheckpointError) as info:
        load_policy(p)
    assert str(info.value) == (
        f"{p}: not a policy file of rmp-envs (it holds a list, not a dict); {VALID_FILE}"
    )
    torch.save({"weights": 1, "epoch": 3}, p)
    with pytest.raises(CheckpointError) as info:
        load_policy(p)
    assert str(info.value) == (
        f"{p}: not a policy file of rmp-envs (a dict with keys ['epoch', 'weights']); {VALID_FILE}"
    )
    p.write_text("name,env\nmlp,2d1level\n")
    with pytest.raises(CheckpointError) as info:
        load_policy(p)
    # the part in the inner parentheses is torch's own wording
    assert re.fullmatch(
        re.escape(f"{p}: not a policy file of rmp-envs (the restricted loader refused it: it is ")
        + re.escape("not a torch.save file of tensors and plain containers (")
        + r"[^\n]+"
        + re.escape(f")); {VALID_FILE}"),
        str(info.value),
    ), str(info.value)
    with pytest.raises(FileNotFoundError) as info:
        load_policy(tmp_path / "missing.pt")
    assert str(info.value) == f"{tmp_path / 'missing.pt'}: no such policy file ({VALID_FILE})"
    assert VALID_FILE == (
        "a policy file is a torch.save zip written by policies.base.BasePolicy.save: a dict "
        "{'format': 'rmp-envs-policy', 'version': 2, 'header': <JSON string with ['action_high', "
        "'action_low', 'config', 'dtype', 'env_id', 'name']>, 'state_dict': {<name>: <tensor>}} "
        "that loads with torch.load(weights_only=True)"
    )


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        (
            {"version": 3},
            "{p}: policy file version 3 is not supported by this version of rmp-envs (it reads "
            "version 2); use the rmp-envs version that wrote it or retrain the policy",
        ),
        (
            {"header": "{not json"},
            "{p}: not a policy file of rmp-envs (its header is not valid JSON: Expecting property "
            "name enclosed in double quotes: line 1 column 2 (char 1)); {valid}",
        ),
        (
            {"header": {"name": "mlp", "env_id": ENV, "config": {}}},
            "{p}: invalid policy file header: missing keys ['action_high', 'action_low', "
            "'dtype'], unknown keys []; {valid}",
        ),
        (
            {"header": _header(name="ppo")},
            "{p}: invalid policy file header: name 'ppo' is not one of ['expert', 'rmpfusion', "
            "'mlp', 'mlp-large', 'mlp-ego', 'rmpflow']; {valid}",
        ),
        (
            {"header": _header(env_id="cartpole")},
            "{p}: invalid policy file header: unknown env id 'cartpole'; valid ids: "
            "['rmp_envs/2d1level-v0', 'rmp_envs/2d2level-v0', 'rmp_envs/FrankaObstacle-v0']; "
            "{valid}",
        ),
        (
            {"header": _header(dtype="int8")},
            "{p}: invalid policy file header: dtype 'int8' is not one of ['float32', 'float64']; "
            "{valid}",
        ),
        (
            {"header": _header(dtype="float64")},
            "{p}: its tensors have dtypes ['torch.float32'] but the header says torch.float64; a "
            "policy file holds one floating dtype",
        ),
        (
            {"header": _header(config={"seed": 0, "width": 3})},
            "{p}: its header does not build a policy: make_policy('mlp', 'rmp_envs/2d1level-v0', "
            "**{'seed': 0, 'width': 3}) failed: unexpected arguments ['width'] for "
            "rmp_envs/2d1level-v0",
        ),
        (
            {"header": _header(action_high=[100.0, 50.0])},
            "{p}: it was saved with the action box low=[-100.0, -100.0], high=[100.0, 50.0], but "
            "the task spec of rmp_envs/2d1level-v0 is now low=[-100.0, -100.0], high=[100.0, "
            "100.0]; it was trained for a different version of the task: retrain it",
        ),
    ],
)
def test_invalid_files_exact_messages(tmp_path, kwargs, message):
    p = _write(tmp_path / "bad.pt", **kwargs)
    with pytest.raises(CheckpointError) as info:
        load_policy(p)
    assert str(info.value) == message.replace("{p}", str(p)).replace("{valid}", VALID_FILE)


def test_tensor_mismatches_are_named(tmp_path):
    sd = make_policy("mlp", ENV, seed=0).state_dict()
    wrong = dict(sd)
    wrong["action_net.weight"] = torch.zeros(3, wrong["action_net.weight"].shape[1])
    with pytest.raises(CheckpointError) as info:
        load_policy(_write(tmp_path / "a.pt", state_dict=wrong))
    assert str(info.value) == (
        f"{tmp_path / 'a.pt'}: tensor shapes/dtypes do not match the 'mlp' policy for "
        f"rmp_envs/2d1level-v0: ['action_net.weight: file (3, {sd['action_net.weight'].shape[1]})"
        " vs policy (2, " + f"{sd['action_net.weight'].shape[1]})']; the file was written for a "
        "different policy size: retrain it"
    )
    fewer = {k: v for k, v in sd.items() if k != "out_std"}
    fewer["extra"] = torch.zeros(2)
    with pytest.raises(CheckpointError) as info:
        load_policy(_write(tmp_path / "b.pt", state_dict=fewer))
    assert str(info.value) == (
        f"{tmp_path / 'b.pt'}: its tensors do not match the 'mlp' policy for "
        "rmp_envs/2d1level-v0 built from its config {'seed': 0, 'preset': 'v3'}: missing ['out_std'], "
        "unexpected ['extra'] (14 expected); the file was written by a different version of the "
        "policy: retrain it (rmp-bench run regenerates missing cells)"
    )
    ints = dict(sd)
    ints["out_std"] = torch.ones(2, dtype=torch.int64)
    with pytest.raises(CheckpointError) as info:
        load_policy(_write(tmp_path / "e.pt", state_dict=ints))
    assert "['out_std: file torch.int64 vs policy torch.float32']" in str(info.value)
    broken = dict(sd)
    broken["out_mean"] = torch.tensor([0.0, float("nan")])
    with pytest.raises(CheckpointError) as info:
        load_policy(_write(tmp_path / "c.pt", state_dict=broken))
    assert str(info.value) == (
        f"{tmp_path / 'c.pt'}: tensor 'out_mean' holds NaN or inf; the weights are broken (retrain)"
    )
    with pytest.raises(
        CheckpointError, match=r"its state_dict must map parameter names to tensors"
    ):
        load_policy(_write(tmp_path / "d.pt", state_dict={"w": [1.0, 2.0]}))


def test_subclass_load_checks_the_class(tmp_path):
    from policies.rmp_policy import RMPPolicy

    make_policy("mlp", ENV).save(tmp_path / "m.pt")
    with pytest.raises(CheckpointError) as info:
        load_policy(tmp_path / "m.pt", RMPPolicy)
    assert str(info.value) == (
        f"{tmp_path / 'm.pt'}: holds a MLPPolicy ('mlp'), not a RMPPolicy; load it with "
        "load_policy(path)"
    )


def test_config_must_be_json(tmp_path):
    pol = make_policy("mlp", ENV)
    pol.config["when"] = object()
    with pytest.raises(ValueError, match=r"must hold JSON values only"):
        pol.save(tmp_path / "p.pt")
    assert not (tmp_path / "p.pt").exists()


def test_benchmark_cell_checkpoints_load_through_the_safe_reader(tmp_path):
    """Cell checkpoints (benchmarks.protocol.methods.save_checkpoint: a policy file plus method and
    seed) are read by read_policy_file, so `rmp-bench generalize` loads them into a bigger tree."""
    import torch

    from benchmarks.pipeline.generalize import load_for_obstacles
    from benchmarks.protocol.methods import save_checkpoint
    from policies import make_policy
    from policies.base import CheckpointError
    from policies.files import read_policy_file

    env = "rmp_envs/FrankaObstacle-v0"
    pol = make_policy("rmpfusion", env, seed=3)
    path = save_checkpoint(tmp_path / "policy.pt", pol, "rmpfusion", 3)
    f = read_policy_file(path)
    assert (f.name, f.env_id) == ("rmpfusion", env)
    big = load_for_obstacles(path, 2)
    for k, v in pol.state_dict().items():
        torch.testing.assert_close(big.state_dict()[k], v, rtol=0, atol=0)
    payload = torch.load(path, weights_only=True)
    payload["seed"] = "3"
    torch.save(payload, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="its seed is a str, not an int"):
        read_policy_file(tmp_path / "bad.pt")
