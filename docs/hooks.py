"""MkDocs hooks: pages name public objects; these hooks find where the code defines them.

- A line ``<!-- env-doc rmp_envs/2d2level-v0 -->`` becomes the env's spaces, read from an env made
  with ``gym.make`` (so they cannot drift from the code), followed by its class docstring.
- A line ``<!-- api policies.make_policy -->`` becomes a mkdocstrings ``:::`` block of the module
  that defines the object (packages export lazily, which static analysis cannot follow).
- Sphinx roles in docstrings (``:class:`X` ``) are rendered as plain code.
"""

from __future__ import annotations

import inspect
import re

_MARKER = re.compile(r"^<!-- env-doc (\S+) -->$", re.M)
_API = re.compile(r"^<!-- api (\S+) -->$", re.M)
_HTML_ROLE = re.compile(r":(?:class|func|data|meth|mod|attr|obj):(<code)")
_ROLE = re.compile(r":(?:class|func|data|meth|mod|attr|obj):`~?([^`]+)`")


def _spaces(env) -> str:
    obs = env.observation_space
    lines = ["| key | shape | dtype |", "|---|---|---|"]
    lines += [f"| `{k}` | {tuple(s.shape)} | {s.dtype} |" for k, s in obs.spaces.items()]
    act = env.action_space
    return (
        "\n".join(lines)
        + f"\n\nAction space: `Box({act.low.min():g}, {act.high.max():g}, {tuple(act.shape)},"
        + f" {act.dtype})` (per-axis bounds in the table below); control period"
        + f" {env.unwrapped.dt:g} s; `max_episode_steps` {env.spec.max_episode_steps}.\n"
    )


def _docstring(cls) -> str:
    text = inspect.getdoc(cls) or ""
    text = _ROLE.sub(lambda m: f"`{m.group(1)}`", text)
    text = re.sub(
        r"^(#+) ", lambda m: "#" + m.group(1) + " ", text, flags=re.M
    )  # below the page's h2
    return text.replace("``", "`")


def _render(env_id: str) -> str:
    import gymnasium as gym

    import rmp_envs  # noqa: F401  (registers the ids)

    env = gym.make(env_id)
    try:
        cls = type(env.unwrapped)
        return (
            f"## Spaces of `{env_id}`\n\n{_spaces(env)}\n"
            f"## Manual (`{cls.__name__}` docstring)\n\n{_docstring(cls)}\n"
        )
    finally:
        env.close()


def _api(name: str) -> str:
    import importlib

    module, _, attr = name.rpartition(".")
    obj = getattr(importlib.import_module(module), attr)
    path = f"{obj.__module__}.{obj.__qualname__}" if hasattr(obj, "__qualname__") else name
    return f"::: {path}\n    options:\n      heading_level: 3\n      show_root_full_path: false\n"


def on_page_markdown(markdown: str, **kwargs) -> str:
    markdown = _MARKER.sub(lambda m: _render(m.group(1)), markdown)
    return _API.sub(lambda m: _api(m.group(1)), markdown)


def on_page_content(html: str, **kwargs) -> str:
    return _HTML_ROLE.sub(r"\1", html)
