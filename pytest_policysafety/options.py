"""The plugin's options: one table (flag, ini key, type, bounds, default, help) that declares them
to pytest, parses and checks them, and writes their help. Read once per session into
``config.stash`` (:func:`options_of`). Cheap to import."""

from __future__ import annotations

import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from .files import is_link_loop, kind_of, link_to_nowhere, written_in_place
from .refine.settings import (
    CORRECTION_LEARNING_RATES,
    MAX_CHECKPOINTS,
    MAX_TRIES,
    RECHECK_SEED_STRIDE,
    RefineSettings,
)
from .search import DEFAULT_BATCH, MAX_BATCH, SEARCH_NAMES

#: The refinement's defaults, which the ``--refine-*`` options take.
_REFINE = RefineSettings()
#: Largest ``--refine-seed``: round k's try j seeds pi_c's PPO with N + k + 10**6 x j, and SB3
#: seeds numpy's legacy generator with it, which takes at most 2**32 - 1; this leaves room for
#: every ``--refine-tries`` and any number of rounds short of two billion.
MAX_REFINE_SEED = 2**31 - 1


@dataclass(frozen=True)
class Option:
    """One row of the options table.

    ``field``: the :class:`Options` attribute it fills (``refine.<name>`` for
    :class:`RefineOptions`); ``kind``: ``flag`` (on/off, ini type bool), ``int``, ``float``,
    ``fraction`` (strictly between 0 and 1), ``path`` (relative to the invocation directory, or
    to the ini file's for the ini key), ``text``, ``choice``, or one with its own rule
    (``store``, ``report``, ``artifacts``, ``workers``, ``timeout``, ``activation``); ``minimum`` and
    ``maximum``: the least and greatest value a number may take; ``shown_default``: how the help
    shows the default when ``default`` itself would not say it.
    """

    flag: str
    ini: str
    field: str
    kind: str
    help: str
    default: Any = None
    minimum: float | None = None
    maximum: float | None = None
    metavar: str | None = None
    choices: tuple[str, ...] = ()
    shown_default: str | None = None

    @property
    def dest(self) -> str:
        """The argparse destination: the flag without dashes, with underscores."""
        return self.flag.lstrip("-").replace("-", "_")

    def help_text(self) -> str:
        """The help pytest shows: what it does, its default, its ini key."""
        shown = self.shown_default
        if shown is None and self.default is not None and self.kind != "flag":
            shown = f"{self.default:g}" if isinstance(self.default, float) else str(self.default)
        default = f"; default {shown}" if shown else ""
        return f"{self.help}{default} (ini: {self.ini})"


_ACTIVATION_HELP = ", ".join(["tanh", "relu", "elu", "leaky_relu", "sigmoid", "identity"])

#: Every option of the plugin, in the order ``pytest --help`` lists them.
OPTIONS: tuple[Option, ...] = (
    Option("--policy", "safety_policy", "policy", "path",
           "policy file to test: Stable-Baselines3 .zip, torch.save state_dict, .safetensors, "
           "or TorchScript .pt with --policy-trust", metavar="PATH"),
    Option("--policy-trust", "policy_trust", "policy_trust", "flag",
           "run code from policy files: TorchScript modules, SB3's own loader (which unpickles), "
           "a pickled vecnormalize.pkl", default=False),
    Option("--policy-prefix", "policy_prefix", "policy_prefix", "text",
           "a state_dict or .safetensors policy's actor layers are the keys starting with PREFIX "
           "(e.g. actor.)",
           default="", metavar="PREFIX"),
    Option("--policy-activation", "policy_activation", "policy_activation", "activation",
           f"activation between a state_dict or .safetensors policy's layers: {_ACTIVATION_HELP}",
           default="tanh", metavar="NAME"),
    Option("--policy-normalization", "policy_normalization", "policy_normalization", "path",
           "observation statistics (.npz or .json; SB3's vecnormalize.pkl with --policy-trust) applied "
           "before the policy", metavar="PATH"),
    Option("--policy-max-members", "policy_max_members", "policy_max_members", "int",
           "refuse a policy zip with more members than N, checked before reading",
           default=10_000, minimum=1, metavar="N"),
    Option("--policy-max-member-mb", "policy_max_member_mb", "policy_max_member_mb", "float",
           "refuse a policy zip with a member that inflates to more than MB MiB, checked before reading",
           default=512.0, minimum=1e-6, metavar="MB"),
    Option("--safety-budget", "safety_budget", "budget", "int",
           "rollouts per spec, overriding every spec's budget", minimum=1, metavar="N"),
    Option("--safety-seed", "safety_seed", "seed", "int",
           "seed for every spec, overriding the specs' own", minimum=0, metavar="N"),
    Option("--safety-search", "safety_search", "search", "choice",
           f"falsifier: {', '.join(SEARCH_NAMES)}", default="bo", choices=SEARCH_NAMES),
    Option("--safety-batch", "safety_batch", "batch", "int",
           "points BO proposes at a time: 1 usually spends fewer rollouts, more run side by side on "
           "--safety-workers (the batch changes BO's points, the workers do not; the random search "
           "hands the workers its points in chunks of this size)",
           default=DEFAULT_BATCH, minimum=1, maximum=MAX_BATCH, metavar="N"),
    Option("--safety-report", "safety_report", "report", "report",
           "write a JSON report of every spec to this path", metavar="PATH"),
    Option("--safety-store", "safety_store", "store", "store",
           "counterexamples replayed before each search ('none': off)",
           shown_default="<rootdir>/.policysafety", metavar="PATH"),
    Option("--safety-artifacts", "safety_artifacts", "artifacts", "artifacts",
           "write each failing spec's trajectory, plots and failure map to this directory", metavar="DIR"),
    Option("--safety-render", "safety_render", "render", "flag",
           "with --safety-artifacts, also write a GIF of each counterexample", default=False),
    Option("--safety-workers", "safety_workers", "workers", "workers",
           "worker processes for rollouts (1: in-process)", minimum=1,
           shown_default="the number of cores", metavar="N"),
    Option("--safety-certify", "safety_certify", "certify", "fraction",
           "after a clean search, certify the failure rate is below RATE with independent rollouts "
           "drawn from the spec's uncertainty model (uniform over the bounds unless the spec gives one)",
           metavar="RATE"),
    Option("--safety-confidence", "safety_confidence", "confidence", "fraction",
           "confidence of --safety-certify", default=0.95, metavar="C"),
    Option("--safety-rollout-timeout", "safety_rollout_timeout", "rollout_timeout", "timeout",
           "stop a rollout that runs longer and report it as an environment fault (0: no limit)",
           default=600.0, minimum=0.0, metavar="SECONDS"),
    Option("--refine", "refine", "refine", "flag",
           "refine a failing policy on its counterexamples and re-check it", default=False),
    Option("--refine-out", "refine_out", "refine.out", "path",
           "where --refine writes the refined policy", shown_default="<name>.refined.<ext>", metavar="PATH"),
    Option("--refine-iterations", "refine_iterations", "refine.iterations", "int",
           "refine and re-check at most this many times", default=3, minimum=1, metavar="N"),
    Option("--refine-checks", "refine_checks", "refine.checks", "int",
           "fresh searches, each with its own seed, that the refined policy must pass per spec",
           default=_REFINE.checks, minimum=1, maximum=RECHECK_SEED_STRIDE, metavar="N"),
    Option("--refine-steps", "refine_steps", "refine.steps", "int",
           "PPO steps for the sub-policy pi_c per iteration (doubled after one that corrected nothing)",
           default=_REFINE.subpolicy_steps, minimum=1, metavar="N"),
    Option("--refine-subpolicy", "refine_subpolicy", "refine.subpolicy", "choice",
           "where pi_c learns: 'windows', the states before each failure's saddle step; 'box', also "
           "uniform draws of the spec's box, with the PPO settings pi_old's SB3 archive records "
           "(give it hundreds of thousands of --refine-steps)",
           default=_REFINE.subpolicy, choices=("windows", "box")),
    Option("--refine-window", "refine_window", "refine.window", "int",
           "states before each failure's saddle step that pi_c may start from", default=_REFINE.window,
           minimum=1, metavar="N"),
    Option("--refine-beta", "refine_beta", "refine.beta", "float",
           "weight of the spec penalty in pi_c's reward", default=_REFINE.beta, minimum=0.0, metavar="X"),
    Option("--refine-clip", "refine_clip", "refine.clip", "float",
           "clip epsilon of the correction's PPO objective", default=_REFINE.clip, minimum=1e-6, metavar="X"),
    Option("--refine-lr", "refine_lr", "refine.lr", "float",
           "learning rate of the correction", minimum=1e-9, metavar="X",
           shown_default=f"{CORRECTION_LEARNING_RATES['windows']:g}; "
           f"{CORRECTION_LEARNING_RATES['box']:g} with --refine-subpolicy box"),
    Option("--refine-epochs", "refine_epochs", "refine.epochs", "int",
           "at most this many epochs of the correction, which stops once the failures it corrects pass "
           f"or after {_REFINE.patience} epochs without fewer of them failing, and keeps its best epoch",
           default=_REFINE.epochs, minimum=1, metavar="N"),
    Option("--refine-reward-kept", "refine_reward_kept", "refine.reward_kept", "float",
           "share of pi_old's nominal reward the refined policy must keep on every spec to pass "
           "or be written (0: no line)", default=_REFINE.reward_kept, minimum=0.0, maximum=1.0, metavar="X"),
    Option("--refine-seed", "refine_seed", "refine.seed", "int",
           "seed of the refinement's own randomness: pi_c's PPO, its box draws and the correction "
           "(the searches keep theirs)", default=_REFINE.seed, minimum=0, maximum=MAX_REFINE_SEED,
           metavar="N"),
    Option("--refine-tries", "refine_tries", "refine.tries", "int",
           "refinements per round, each with its own seed, every one checked on every failure known so "
           "far (the earlier tries' finds too); the next round refines the best (costs N times a round)",
           default=_REFINE.tries, minimum=1, maximum=MAX_TRIES, metavar="N"),
    Option("--refine-checkpoints", "refine_checkpoints", "refine.checkpoints", "int",
           "with --refine-subpolicy box: judge N evenly spaced checkpoints of pi_c's training on the "
           "failures and box draws it learns from, replayed, and keep the least failing that keeps "
           "the reward (1: its last)", default=_REFINE.subpolicy_checkpoints, minimum=1,
           maximum=MAX_CHECKPOINTS, metavar="N"),
)  # fmt: skip

_BY_FIELD = {o.field: o for o in OPTIONS}


def flag_of(field: str) -> str:
    """The command-line flag of the option that fills ``field`` (``"seed"`` -> ``--safety-seed``)."""
    return _BY_FIELD[field].flag


def add_options(parser: pytest.Parser) -> None:
    """Declare every option of :data:`OPTIONS` to pytest, with its ini key."""
    group = parser.getgroup("policysafety", "safety specs for RL policies (pytest-policysafety)")
    for option in OPTIONS:
        if option.kind == "flag":
            group.addoption(option.flag, action="store_true", default=False, help=option.help_text())
            parser.addini(option.ini, help=option.help, type="bool", default=False)
        else:
            group.addoption(
                option.flag,
                dest=option.dest,
                default=None,
                choices=option.choices or None,
                metavar=option.metavar,
                help=option.help_text(),
            )
            parser.addini(option.ini, help=option.help, default="")


@dataclass(frozen=True)
class RefineOptions:
    """The ``--refine-*`` settings of a session that refines (``Options.refine``)."""

    #: The refined policy's file, checked writable (None without ``--policy``: nothing to refine).
    out: str | None
    iterations: int
    checks: int
    steps: int
    window: int
    beta: float
    clip: float
    lr: float | None
    epochs: int
    subpolicy: str = _REFINE.subpolicy
    reward_kept: float = _REFINE.reward_kept
    seed: int = _REFINE.seed
    tries: int = _REFINE.tries
    checkpoints: int = _REFINE.subpolicy_checkpoints


@dataclass(frozen=True)
class Options:
    """The plugin's settings for one session, from the command line or the ini file."""

    policy: str | None
    budget: int | None
    seed: int | None
    search: str
    report: str | None
    #: Points BO proposes at a time.
    batch: int = DEFAULT_BATCH
    #: The refine settings when ``--refine`` is on, else None.
    refine: RefineOptions | None = None
    #: Counterexample store directory; None when off (``--safety-store none``).
    store: str | None = None
    artifacts: str | None = None
    render: bool = False
    policy_trust: bool = False
    #: Rollout worker processes; 1 runs rollouts in the test's own process.
    workers: int = 1
    certify: float | None = None
    confidence: float = 0.95
    #: Seconds one rollout may take before it is stopped as a fault; None: no limit.
    rollout_timeout: float | None = 600.0
    #: Key prefix of the actor's layers in a state_dict or .safetensors policy.
    policy_prefix: str = ""
    #: Activation (``policies.ACTIVATION_NAMES`` value) between a state_dict policy's layers.
    policy_activation: str = "Tanh"
    #: Observation statistics applied before the policy (docs/policies.md).
    policy_normalization: str | None = None
    policy_max_members: int = 10_000
    policy_max_member_mb: float = 512.0

    @property
    def bo_batch(self) -> int | None:
        """The batch of BO's search; None for the other searches, which the batch does not change."""
        return self.batch if self.search == "bo" else None

    def policy_load_kwargs(self) -> dict[str, Any]:
        """The keyword arguments of ``load_policy`` these options ask for (besides the path)."""
        from .archives import MIB, ArchiveLimits

        limits = ArchiveLimits(self.policy_max_members, round(self.policy_max_member_mb * MIB))
        return {
            "trust": self.policy_trust,
            "prefix": self.policy_prefix,
            "activation": self.policy_activation,
            "normalization": self.policy_normalization,
            "limits": limits,
        }


def _number(
    config: pytest.Config, name: str, ini: str, minimum: float, kind: type = int, maximum: float | None = None
) -> int | float | None:
    """The option ``--name`` (dest ``name``) or its ini key, as a ``kind`` in [minimum, maximum]."""
    option = "--" + name.replace("_", "-")
    value = config.getoption(name)
    if value is None:
        text = config.getini(ini)
        value = text.strip() if isinstance(text, str) and text.strip() else None
    if value is None:
        return None
    try:
        number = kind(value)
    except ValueError:
        what = "a whole number" if kind is int else "a number"
        raise pytest.UsageError(f"{option} takes {what}, got {value!r}") from None
    if isinstance(number, float) and not math.isfinite(number):
        raise pytest.UsageError(f"{option} takes a finite number, got {value!r}")
    if number < minimum:
        raise pytest.UsageError(f"{option} must be at least {minimum}, got {number}")
    if maximum is not None and number > maximum:
        raise pytest.UsageError(f"{option} must be at most {maximum}, got {number}")
    return number


def _path(config: pytest.Config, name: str, ini: str) -> str | None:
    value = config.getoption(name)
    if value:
        return str(Path(config.invocation_params.dir, value))
    text = config.getini(ini)
    if text:
        base = config.inipath.parent if config.inipath else config.rootpath
        return str(Path(base, text))
    return None


def _store(config: pytest.Config) -> str | None:
    given = config.getoption("safety_store") or config.getini("safety_store") or ""
    if given.strip().lower() == "none":
        return None
    store = _path(config, "safety_store", "safety_store") or str(config.rootpath / ".policysafety")
    if not _asks_for_help(config):
        _folder_on_the_way("--safety-store", Path(store))
    return store


def _report(config: pytest.Config) -> str | None:
    report = _path(config, "safety_report", "safety_report")
    if report is None:
        return None
    if _asks_for_help(config):
        return report
    if Path(report).is_dir():
        raise pytest.UsageError(f"--safety-report must be a file path, but {report} is a directory")
    _nothing_on_the_way(f"--safety-report {report}", Path(report))
    if not written_in_place(Path(report)):
        _writable_in(f"--safety-report {report}", _replaced_in(Path(report)))
    elif not Path(report).exists():
        raise pytest.UsageError(
            f"--safety-report {report} does not exist: a process's descriptor (/dev/fd, /proc) is "
            "written into only when it is there"
        )
    return report


def _artifacts(config: pytest.Config) -> str | None:
    folder = _path(config, "safety_artifacts", "safety_artifacts")
    if folder is None:
        return None
    if not _asks_for_help(config):
        _folder_on_the_way("--safety-artifacts", Path(folder))
        _writable_in(f"--safety-artifacts {folder}", Path(folder))
    return folder


def _asks_for_help(config: pytest.Config) -> bool:
    """``pytest --help``: it writes nothing, so no output path is checked (an ini file's path
    meant for CI must not stop ``--help`` on another machine)."""
    return bool(getattr(config.option, "help", False))


def _replaced_in(path: Path) -> Path:
    """The folder :func:`write_atomic` creates its temporary file in for ``path``: the folder of
    the file a link points to."""
    return Path(os.path.realpath(path)).parent


def _writable_in(what: str, folder: Path) -> None:
    """Raise ``pytest.UsageError`` (``what`` names the option and path) unless a file can be
    created in ``folder``, or in its nearest existing ancestor when it does not exist yet."""
    existing = next(p for p in (folder, *folder.parents) if p.exists())
    try:  # a probe file: permission bits alone do not tell (root, read-only mounts, /proc)
        with tempfile.TemporaryFile(dir=existing):
            pass
    except OSError as exc:
        raise pytest.UsageError(
            f"{what} cannot be written: nothing can be created in {existing} ({exc.strerror})"
        ) from None


def why_unwritable(path: Path, exc: OSError) -> str:
    """Why writing ``path`` raised ``exc``, for a message: what blocks its folder ("<folder> is a
    file"), else the reason and the file it concerns."""
    blocked = _file_on_the_way(path.parent, follow=True)
    if blocked is not None:
        return f"{blocked} is {kind_of(blocked)}"
    return f"{exc.strerror}: {exc.filename}" if exc.strerror and exc.filename else str(exc)


def _folder_on_the_way(flag: str, folder: Path) -> None:
    """Raise ``pytest.UsageError`` naming ``flag`` when ``folder`` (a directory option's value,
    created if missing) or one of its ancestors exists and is not a directory."""
    blocked = _file_on_the_way(folder)
    if blocked is not None:
        raise pytest.UsageError(
            f"{flag} must be a directory (it is created if missing), but {blocked} is {kind_of(blocked)}"
        )


def _file_on_the_way(directory: Path, follow: bool = False) -> Path | None:
    """The first existing non-directory among ``directory`` and its ancestors, or None; a
    symbolic link that leads to nothing is one too, a loop always, a link to a missing target
    unless ``follow`` (a file option: :func:`~.files.write_atomic` follows the link and makes the
    target's folders; a directory option's folder cannot be made there)."""
    for path in (directory, *directory.parents):
        if link_to_nowhere(path) is not None:
            return None if follow and not is_link_loop(path) else path
        if path.exists():
            return None if path.is_dir() else path
    return None


def _nothing_on_the_way(what: str, path: Path) -> None:
    """Raise ``pytest.UsageError`` (``what`` names the file option and its path) when a folder on
    ``path``'s way is not a folder (:func:`_file_on_the_way`, links followed) or ``path`` itself
    is a loop of symbolic links: writing it would replace the link, and resolving it fails. A link
    to a file or a folder that does not exist yet is followed, and the target made."""
    blocked = _file_on_the_way(path.parent, follow=True)
    if blocked is None and is_link_loop(path):
        blocked = path
    if blocked is not None:
        raise pytest.UsageError(f"{what} cannot be written: {blocked} is {kind_of(blocked)}")


def default_output(policy: str | Path) -> Path:
    """``<name>.refined.<ext>`` next to the input policy."""
    policy = Path(policy)
    return policy.with_name(f"{policy.stem}.refined{policy.suffix}")


def refined_output(policy: str, out: str | None) -> str:
    """The file ``--refine`` writes: ``out``, else :func:`default_output` of ``policy``.

    Raises ``pytest.UsageError`` before any work when it cannot be written: it is the input
    policy, a directory, a device or a pipe, below a file, or in a directory without write
    permission.
    """
    given = out is not None
    path = Path(out) if given else default_output(policy)
    what = f"--refine-out {path}" if given else f"--refine-out (default {path})"
    _nothing_on_the_way(what, path)
    if os.path.realpath(path) == os.path.realpath(policy):
        raise pytest.UsageError(f"{what} is the input policy: the refined policy never overwrites it")
    if path.is_dir():
        raise pytest.UsageError(f"{what} must be a file path, but it is a directory")
    if path.exists() and not path.is_file():  # a device or a pipe: the policy must be a file to run
        raise pytest.UsageError(f"{what} must be a file path, but it is {kind_of(path)}")
    if written_in_place(path):  # /dev/stdout, /proc/...: no place for a policy file
        raise pytest.UsageError(
            f"{what} must be a file path, not a process's descriptor (/dev/stdout, /proc)"
        )
    _writable_in(what, _replaced_in(path))
    return str(path)


def _timeout(config: pytest.Config, option: Option) -> float | None:
    """``--safety-rollout-timeout`` in seconds (default 600); 0 turns the limit off (None)."""
    value = _number(config, option.dest, option.ini, option.minimum, float)
    if value is None:
        return option.default
    return None if value == 0 else float(value)


def _fraction(config: pytest.Config, option: Option) -> float | None:
    value = _number(config, option.dest, option.ini, 0.0, float)
    if value is None:
        return option.default
    if not 0.0 < value < 1.0:
        raise pytest.UsageError(f"{option.flag} must lie strictly between 0 and 1, got {value}")
    return value


def _workers(config: pytest.Config, option: Option) -> int:
    given = _number(config, option.dest, option.ini, option.minimum)
    if given is not None:
        return int(given)
    if hasattr(config, "workerinput"):  # an xdist worker: xdist already spreads the specs over cores
        return 1
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1


#: ``--policy-activation`` names -> the activation's name in ``load_policy`` (torch's class name).
ACTIVATIONS = {
    "tanh": "Tanh",
    "relu": "ReLU",
    "elu": "ELU",
    "leaky_relu": "LeakyReLU",
    "sigmoid": "Sigmoid",
    "identity": "Identity",
}


def _activation(config: pytest.Config, option: Option) -> str:
    given = (config.getoption(option.dest) or config.getini(option.ini) or option.default).strip()
    if given.lower() not in ACTIVATIONS:
        raise pytest.UsageError(f"--policy-activation must be one of {list(ACTIVATIONS)}, got {given!r}")
    return ACTIVATIONS[given.lower()]


def _value(config: pytest.Config, option: Option) -> Any:
    """The checked value of one option, from the command line, else the ini file, else its default."""
    kind = option.kind
    if kind == "flag":
        return bool(config.getoption(option.dest) or config.getini(option.ini))
    if kind in ("int", "float"):
        value = _number(
            config, option.dest, option.ini, option.minimum, int if kind == "int" else float, option.maximum
        )
        return option.default if value is None else value
    if kind == "path":
        return _path(config, option.dest, option.ini)
    if kind == "text":
        return config.getoption(option.dest) or config.getini(option.ini) or option.default
    if kind == "choice":
        value = config.getoption(option.dest) or config.getini(option.ini) or option.default
        if value not in option.choices:
            raise pytest.UsageError(f"{option.flag} must be one of {list(option.choices)}, got {value!r}")
        return value
    rules = {
        "fraction": _fraction,
        "timeout": _timeout,
        "workers": _workers,
        "activation": _activation,
        "store": lambda c, o: _store(c),
        "report": lambda c, o: _report(c),
        "artifacts": lambda c, o: _artifacts(c),
    }
    return rules[kind](config, option)


def read_options(config: pytest.Config) -> Options:
    """Every option of :data:`OPTIONS`, checked; raises ``pytest.UsageError`` naming the option
    on a bad value (whether or not the option's feature is on)."""
    values = {option.field: _value(config, option) for option in OPTIONS}
    refine = {f.split(".", 1)[1]: v for f, v in values.items() if f.startswith("refine.")}
    plain = {f: v for f, v in values.items() if not f.startswith("refine.")}
    if plain["refine"] and refine["checkpoints"] > 1 and refine["subpolicy"] != "box":
        raise pytest.UsageError(
            f"--refine-checkpoints {refine['checkpoints']} judges pi_c's checkpoints in box mode only: "
            "give --refine-subpolicy box, or leave it at 1"
        )
    if plain["refine"] and plain["policy"] is not None:
        refine["out"] = refined_output(plain["policy"], refine["out"])
    plain["refine"] = RefineOptions(**refine) if plain["refine"] else None
    return Options(**plain)


OPTIONS_KEY = pytest.StashKey[Options]()


def options_of(config: pytest.Config) -> Options:
    """The session's options, read once (by ``pytest_configure``) and kept in ``config.stash``."""
    if OPTIONS_KEY not in config.stash:
        config.stash[OPTIONS_KEY] = read_options(config)
    return config.stash[OPTIONS_KEY]
