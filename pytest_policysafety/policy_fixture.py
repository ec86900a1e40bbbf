"""Where a spec's policy comes from: the ``--policy`` file, or a ``safety_policy`` fixture override.

The plugin's own ``safety_policy`` fixture loads ``--policy``. A conftest.py may override it to
return a policy made in code; then the spec's provenance is that fixture (the store, the JSON
report and the ``Reproduce:`` line name it, not the ``--policy`` file, which never ran).
"""

from __future__ import annotations

import inspect
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pytest

#: The pytest fixture the plugin provides with the loaded policy (``--policy``).
POLICY_FIXTURE = "safety_policy"
#: A ``concurrent.futures.Executor`` for rollouts, or None for ``--safety-workers`` processes.
EXECUTOR_FIXTURE = "safety_executor"
_PLUGIN = "pytest_policysafety.plugin"


def _definitions(item: pytest.Item) -> list[Any]:
    """The ``safety_policy`` fixture definitions visible to ``item``, the one used last.

    pytest has no public API for which definition of a fixture an item uses, so this reads the
    item's ``_fixtureinfo``; without one, none is found and the plugin's own is assumed."""
    info = getattr(item, "_fixtureinfo", None)
    return list(getattr(info, "name2fixturedefs", {}).get(POLICY_FIXTURE, ()))


def _function(definition: Any) -> Any:
    func = getattr(definition, "func", None)
    return getattr(func, "_get_wrapped_function", lambda: func)()


def _is_plugins(definition: Any) -> bool:
    return getattr(_function(definition), "__module__", None) == _PLUGIN


def policy_origin(item: pytest.Item) -> str | None:
    """None when ``item``'s policy is the plugin's (``--policy``), else ``<file>::safety_policy``
    of the override in use (its file relative to the rootdir)."""
    definitions = _definitions(item)
    if not definitions or _is_plugins(definitions[-1]):
        return None
    func = _function(definitions[-1])
    try:
        source = Path(inspect.getsourcefile(func) or "")
        shown = source.relative_to(item.config.rootpath).as_posix()
    except (TypeError, ValueError):
        shown = getattr(func, "__module__", "?")
    return f"{shown}::{POLICY_FIXTURE}"


def needs_policy_file(item: pytest.Item) -> bool:
    """Whether ``item`` runs the plugin's fixture: it requests ``safety_policy`` and either no
    override exists or the overrides in use request the one they override, down to the plugin's."""
    definitions = _definitions(item)
    while definitions:
        if _is_plugins(definitions[-1]):
            return True
        if POLICY_FIXTURE not in getattr(definitions[-1], "argnames", ()):
            return False
        definitions.pop()
    return False


def check_policy_given(config: pytest.Config, items: Sequence[pytest.Item]) -> None:
    """Raise ``pytest.UsageError`` (exit status 4) when collected safety specs need the
    ``--policy`` file and it is empty or not given: an unset ``$POLICY`` in
    ``pytest --policy=$POLICY`` must not pass a CI gate by skipping every spec."""
    given = config.getoption("policy")
    if given is not None and given.strip():
        return
    if given is None and str(config.getini("safety_policy") or "").strip():
        return
    needing = [
        i.nodeid for i in items if hasattr(getattr(i, "obj", None), "safety_spec") and needs_policy_file(i)
    ]
    if not needing:
        return
    what = (
        "--policy is empty"
        if given is not None
        else "no policy to test (no --policy, and the ini key safety_policy is unset or empty)"
    )
    specs = f"{len(needing)} safety specs need one" if len(needing) > 1 else "a safety spec needs one"
    more = f" and {len(needing) - 1} more" if len(needing) > 1 else ""
    raise pytest.UsageError(
        f"{what}: {specs} ({needing[0]}{more}); pass --policy=PATH, set safety_policy in the ini "
        "file, or override the safety_policy fixture"
    )


def provenance(origin: str | None) -> dict[str, str] | None:
    """How the store and the JSON report name a spec's policy: ``{"fixture": origin}`` for a
    fixture override (``origin``: ``<file>::safety_policy``), None for the ``--policy`` file."""
    return {"fixture": origin} if origin is not None else None
