"""The manual: the site builds strictly, its code runs, its tables match the code and results/.

- ``mkdocs build --strict`` (broken links, missing pages, docstrings mkdocstrings cannot read);
- every ```` ```python ```` block of README.md and docs/ runs, the blocks of one file in order in one
  namespace, in a fresh process (a block preceded by a ``<!-- no-test ... -->`` line is left out:
  only blocks that need long runs carry it);
- the README's environment table lists each registered env's observation keys and shapes;
- the generated result blocks equal what ``rmp-bench leaderboard --update`` writes from results/;
- no tracked text file tells how the project was made (its history, before/after timings).
"""

from __future__ import annotations

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOC_FILES = sorted([ROOT / "README.md", *(ROOT / "docs").rglob("*.md")])
GENERATED = [
    ROOT / "README.md",
    ROOT / "results" / "README.md",
    ROOT / "docs" / "results.md",
    ROOT / "docs" / "fidelity.md",
]

_FENCE = re.compile(r"^```python\n(.*?)^```$", re.S | re.M)
_NO_TEST = re.compile(r"<!-- no-test\b[^>]*-->\s*$")


def python_blocks(path: Path) -> list[tuple[int, str]]:
    """``(first line, source)`` of every executed ```` ```python ```` block of a Markdown file."""
    text = path.read_text(encoding="utf-8")
    blocks = []
    for m in _FENCE.finditer(text):
        before = text[: m.start()].rstrip("\n").rsplit("\n", 1)[-1]
        if _NO_TEST.search(before):
            continue
        blocks.append((text.count("\n", 0, m.start()) + 2, m.group(1)))
    return blocks


# --------------------------------------------------------------------------------------------------
# the site


def test_mkdocs_build_strict(tmp_path):
    for module in ("mkdocs", "material", "mkdocstrings_handlers.python"):
        if importlib.util.find_spec(module.split(".")[0]) is None:
            pytest.skip(f"{module} is not installed (pip install -e '.[docs]')")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "NO_MKDOCS_2_WARNING": "1"}
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "-q", "-d", str(tmp_path / "site")],
        cwd=ROOT,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert (tmp_path / "site" / "envs" / "franka" / "index.html").exists()
    page = (tmp_path / "site" / "envs" / "2d2level" / "index.html").read_text(encoding="utf-8")
    assert "obstacles" in page and "(2, 3)" in page  # the hook quoted the env's spaces


# --------------------------------------------------------------------------------------------------
# code blocks

_RUNNER = """
import sys
ns = {"__name__": "__main__"}
for path, line, source in BLOCKS:
    code = compile("\\n" * (line - 1) + source, path, "exec")
    exec(code, ns)
"""


@pytest.mark.parametrize(
    "path", [p for p in DOC_FILES if python_blocks(p)], ids=lambda p: str(p.relative_to(ROOT))
)
def test_code_blocks_run(path, tmp_path):
    blocks = [(str(path), line, src) for line, src in python_blocks(path)]
    script = tmp_path / "blocks.py"
    script.write_text(f"BLOCKS = {blocks!r}\n{_RUNNER}", encoding="utf-8")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "MUJOCO_GL": "egl"}
    proc = subprocess.run(
        [sys.executable, str(script)],
        cwd=tmp_path,  # a block that writes files writes them here
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, f"a code block of {path} failed:\n{proc.stderr[-4000:]}"


def test_the_manual_has_code_to_run():
    """Most blocks run: the exclusion marker cannot silently empty the test above."""
    executed = sum(len(python_blocks(p)) for p in DOC_FILES)
    total = sum(len(_FENCE.findall(p.read_text(encoding="utf-8"))) for p in DOC_FILES)
    assert executed >= 6 and executed >= 0.8 * total, (executed, total)


def test_no_test_marker_excludes_only_the_next_block(tmp_path):
    md = tmp_path / "x.md"
    md.write_text(
        "```python\na = 1\n```\n\n<!-- no-test: long -->\n```python\nb = 2\n```\n"
        "\n```python\nc = 3\n```\n",
        encoding="utf-8",
    )
    assert python_blocks(md) == [(2, "a = 1\n"), (11, "c = 3\n")]


# --------------------------------------------------------------------------------------------------
# the README's environment table against the registered envs

_ROW = re.compile(r"^\| `(rmp_envs/[^`]+)` \| (.*?) \| (.*?) \| (.*?) \|$", re.M)
_KEY_SHAPE = re.compile(r"`(\w+)` \(([\d, ]+)\)")


def _readme_env_rows() -> dict[str, dict[str, tuple[int, ...]]]:
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    rows = {}
    for env_id, observation, _action, _end in _ROW.findall(text):
        rows[env_id] = {
            k: tuple(int(n) for n in shape.replace(" ", "").split(",") if n)
            for k, shape in _KEY_SHAPE.findall(observation)
        }
    return rows


def test_readme_env_table_matches_the_observation_spaces():
    import gymnasium as gym

    import rmp_envs

    rows = _readme_env_rows()
    assert set(rows) == set(rmp_envs.ENV_IDS)
    for env_id, keys in rows.items():
        if "Franka" in env_id and importlib.util.find_spec("mujoco") is None:
            continue
        env = gym.make(env_id)
        try:
            spaces = env.observation_space.spaces
            assert keys == {k: tuple(s.shape) for k, s in spaces.items()}, env_id
        finally:
            env.close()


# --------------------------------------------------------------------------------------------------
# generated result blocks


def test_generated_blocks_match_results():
    pytest.importorskip("pandas")
    pytest.importorskip("scipy")
    from benchmarks.report.summary import update_results_docs

    for path in GENERATED:
        assert "<!-- results:start" in path.read_text(encoding="utf-8"), path
    stale = update_results_docs(ROOT / "results", GENERATED, write=False)
    fix = "rmp-bench leaderboard --update " + " ".join(str(p.relative_to(ROOT)) for p in GENERATED)
    assert not stale, f"{[str(p) for p in stale]} differ from results/: run `{fix}`"


def test_update_markdown_rewrites_only_the_blocks():
    pytest.importorskip("pandas")
    pytest.importorskip("scipy")
    from benchmarks.report.summary import results_block, update_markdown

    rows = [
        {"env": "2d1level", "method": m, "seed": s, "success_rate": v, "collision_rate": 1 - v}
        for m, s, v in [("rmpfusion", 0, 1.0), ("rmpfusion", 1, 1.0), ("mlp", 0, 0.25)]
    ]
    text = "intro\n<!-- results:start -->\nold\n<!-- results:end -->\nmid\n"
    text += "<!-- results:start suite -->\n<!-- results:end -->\nend\n"
    new = update_markdown(text, rows)
    assert new.startswith("intro\n<!-- results:start -->\n") and new.endswith("end\n")
    assert "old" not in new and "\nmid\n" in new
    assert results_block(rows, "suite") in new
    assert "`rmpfusion` (the expert's tree with learned weights) succeeds in 100 %" in new
    assert "the MLP baselines succeed in 25 % with 75 % collisions" in new
    assert update_markdown(new, rows) == new  # idempotent
    with pytest.raises(ValueError, match="unknown results block 'nope'; known: headline"):
        update_markdown("<!-- results:start nope -->\n<!-- results:end -->", rows)


# --------------------------------------------------------------------------------------------------
# no history

HISTORY = re.compile(
    "|".join(
        [
            r"\bsessions?[ -]?\d",  # the word followed by a number
            r"\b(?:this|that|previous|last|next|earlier|later|each|every|one|first|same) sessions?\b",
            r"\bin sessions?\b",
            r"\bsession['’]s\b",
            r"\bsittings?\b",
            r"\d ?(?:ms|s|min)\b ?(?:->|→) ?\d",  # a before -> after timing
        ]
    ),
    re.I,
)
_DATA = {".csv", ".json", ".png", ".gif", ".jpg", ".pt", ".npz", ".mp4", ".zip", ".hdf5"}


def test_history_pattern_catches_the_usual_words():
    w, sit = "session", "sitting"  # joined: no tracked file holds the phrases
    for text in (
        f"in {w} 12",
        f"{w}s 1-4",
        f"the {w}-5 protocol",
        f"this {w}",
        f"the previous {w}'s rows",
        f"one {sit}",
        "7.6 s -> 0.8 s",
    ):
        assert HISTORY.search(text), text
    for text in (
        "start_new_session=True",
        "an interactive session",
        "a Ray session starts",
        "sitting_duck",
    ):
        assert not HISTORY.search(text), text


def test_no_project_history_in_tracked_files():
    try:
        files = (
            subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True)
            .stdout.decode()
            .split("\0")
        )
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout: no list of tracked files")
    hits = []
    this = Path(__file__).resolve().relative_to(ROOT).as_posix()  # quotes the words it bans
    for name in filter(None, files):
        path = ROOT / name
        if name == this or path.suffix.lower() in _DATA or not path.is_file():
            continue
        try:
            text = path.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            continue
        for n, line in enumerate(text.splitlines(), 1):
            if HISTORY.search(line):
                hits.append(f"{name}:{n}: {line.strip()[:120]}")
    assert not hits, "say what is, not how it came to be:\n" + "\n".join(hits)


def test_leaderboard_update_command(tmp_path, capsys):
    pytest.importorskip("pandas")
    pytest.importorskip("scipy")
    pytest.importorskip("tyro")
    from benchmarks.cli import main

    out = tmp_path / "results"
    out.mkdir()
    import pandas as pd

    board = pd.read_csv(ROOT / "results" / "leaderboard.csv")
    dagger = board[(board.env == "2d1level") & (board.method == "mlp")].assign(method="mlp+dagger")
    pd.concat([board, dagger]).to_csv(out / "leaderboard.csv", index=False)
    page = tmp_path / "page.md"
    page.write_text("# x\n<!-- results:start dagger -->\nstale\n<!-- results:end -->\n")
    assert main(["leaderboard", "--out", str(out), "--update", str(page)]) == 0
    text = page.read_text()
    assert "stale" not in text and "| 2d1level | mlp+dagger |" in text
    assert "| 2d1level | mlp |" not in text  # the dagger view holds only DAgger rows
    plain = tmp_path / "plain.md"
    plain.write_text("no blocks\n")
    capsys.readouterr()
    assert main(["leaderboard", "--out", str(out), "--update", str(plain)]) == 1
    assert "has no <!-- results:start --> ... <!-- results:end --> block" in capsys.readouterr().err
