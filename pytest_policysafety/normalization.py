"""Observation normalisation for policies trained behind SB3's ``VecNormalize``.

A policy trained in a ``VecNormalize`` environment sees normalised observations; run on raw ones
it acts on nonsense. Its statistics go in a non-pickle file, ``.npz`` or ``.json``, with:

* ``mean``: (obs_dim,) running mean of the observations;
* ``var``: (obs_dim,) running variance (>= 0);
* ``epsilon``: added to ``var`` before the square root (SB3's default 1e-8);
* ``clip``: normalised observations are clipped to ``[-clip, clip]`` (SB3's ``clip_obs``, 10).

:func:`save_normalization` writes it from a ``VecNormalize``. SB3's own ``vecnormalize.pkl`` is a
pickle (loading it runs code stored in it), so it is read only with ``trust=True``
(``--policy-trust``).
"""

from __future__ import annotations

import json
import math
import pickle
import zipfile
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .errors import PolicyError
from .files import kind_of, why_missing

#: The names of the file's entries, in the order written.
FIELDS = ("mean", "var", "epsilon", "clip")


@dataclass(frozen=True, eq=False)
class ObservationNormalization:
    """``clip((obs - mean) / sqrt(var + epsilon), -clip, clip)``, as ``VecNormalize.normalize_obs``
    computes it (in float64, then float32): ``mean``, ``var``: (obs_dim,) float64."""

    path: str
    mean: np.ndarray
    var: np.ndarray
    epsilon: float
    clip: float

    @property
    def obs_dim(self) -> int:
        return int(self.mean.size)

    def normalizer(self, shape: tuple[int, ...]) -> Callable[[np.ndarray], np.ndarray]:
        """observation ``shape`` -> its normalised float32 copy (the statistics reshaped once)."""
        mean, scale = self.mean.reshape(shape), np.sqrt(self.var + self.epsilon).reshape(shape)
        low, high, float32 = -self.clip, self.clip, np.float32
        return lambda observation: np.clip((observation - mean) / scale, low, high).astype(float32)


def _checked(path: str, values: dict[str, Any]) -> ObservationNormalization:
    missing = [name for name in FIELDS if name not in values]
    if missing:
        raise PolicyError(f"{path}: observation normalisation file lacks {missing} (it needs {list(FIELDS)})")
    try:
        mean = np.asarray(values["mean"], dtype=np.float64).reshape(-1)
        var = np.asarray(values["var"], dtype=np.float64).reshape(-1)
        epsilon, clip = float(np.asarray(values["epsilon"]).item()), float(np.asarray(values["clip"]).item())
    except (TypeError, ValueError) as exc:
        raise PolicyError(f"{path}: observation normalisation values must be numbers: {exc}") from None
    if mean.shape != var.shape or mean.size == 0:
        raise PolicyError(
            f"{path}: 'mean' and 'var' must be vectors of one size, got {mean.size} and {var.size} values"
        )
    problems = [
        problem
        for problem, bad in (
            ("'mean' is not finite", not np.isfinite(mean).all()),
            ("'var' must be finite and >= 0", not (np.isfinite(var).all() and (var >= 0).all())),
            ("'epsilon' must be finite and >= 0", not (math.isfinite(epsilon) and epsilon >= 0)),
            ("'clip' must be > 0", not clip > 0),
            ("var + epsilon must be > 0", (var + epsilon <= 0).any()),
        )
        if bad
    ]
    if problems:
        raise PolicyError(f"{path}: observation normalisation: {problems[0]}")
    return ObservationNormalization(path, mean, var, epsilon, clip)


def _from_vec_normalize(path: str, vec_normalize: Any) -> ObservationNormalization:
    rms = getattr(vec_normalize, "obs_rms", None)
    if not getattr(vec_normalize, "norm_obs", True):
        raise PolicyError(f"{path}: this VecNormalize does not normalise observations (norm_obs=False)")
    if rms is None or isinstance(rms, dict):
        raise PolicyError(f"{path}: only VecNormalize statistics of one Box observation are supported")
    return _checked(
        path,
        {"mean": rms.mean, "var": rms.var, "epsilon": vec_normalize.epsilon, "clip": vec_normalize.clip_obs},
    )


def load_normalization(path: str | Path, *, trust: bool = False) -> ObservationNormalization:
    """Read observation statistics from ``.npz`` or ``.json`` (never unpickled), or, only with
    ``trust``, from SB3's pickled ``vecnormalize.pkl``. Raises :class:`PolicyError` naming the file."""
    shown = str(path)
    path = Path(path)
    if path.exists() and not path.is_file():
        raise PolicyError(f"{shown}: {kind_of(path)}, not an observation normalisation file")
    if not path.is_file():
        raise PolicyError(f"{shown}: no such observation normalisation file{why_missing(path)}")
    try:
        with path.open("rb") as f:
            head = f.read(1)
        is_zip = zipfile.is_zipfile(path)
    except OSError as exc:  # the file exists but its bytes cannot be read (EIO, EACCES, gone)
        raise PolicyError(
            f"{shown}: cannot read the observation normalisation file: {exc.strerror or exc}"
        ) from None
    if is_zip:  # .npz
        try:
            with np.load(path, allow_pickle=False) as npz:
                values = {name: npz[name] for name in npz.files if name in FIELDS}
        except (ValueError, OSError, zipfile.BadZipFile, EOFError) as exc:
            raise PolicyError(f"{shown}: unreadable .npz observation normalisation file: {exc}") from None
        return _checked(shown, values)
    if head == b"\x80":
        if not trust:
            raise PolicyError(
                f"{shown}: a pickle (SB3's vecnormalize.pkl); loading it runs code stored in it, so it is "
                "read only with --policy-trust. Or convert it once: "
                "pytest_policysafety.save_normalization(VecNormalize.load(path, venv), 'obs.npz')"
            )
        try:
            with path.open("rb") as f:
                vec_normalize = pickle.load(f)  # noqa: S301 - the user trusts this file (--policy-trust)
        except Exception as exc:
            raise PolicyError(f"{shown}: unpickling failed: {type(exc).__name__}: {exc}") from None
        return _from_vec_normalize(shown, vec_normalize)
    try:
        values = json.loads(path.read_text())
    except (UnicodeDecodeError, json.JSONDecodeError, RecursionError) as exc:
        raise PolicyError(
            f"{shown}: not an observation normalisation file (.npz, .json, or a vecnormalize.pkl with "
            f"--policy-trust): {type(exc).__name__}"
        ) from None
    if not isinstance(values, dict):
        raise PolicyError(f"{shown}: observation normalisation JSON must be an object with {list(FIELDS)}")
    return _checked(shown, values)


def save_normalization(vec_normalize: Any, path: str | Path) -> Path:
    """Write the observation statistics of an SB3 ``VecNormalize`` to ``path``: ``.json`` when the
    name ends so, else ``.npz`` (numpy adds the suffix if missing). Returns the path written."""
    stats = _from_vec_normalize(str(path), vec_normalize)
    path = Path(path)
    values = {"mean": stats.mean, "var": stats.var, "epsilon": stats.epsilon, "clip": stats.clip}
    if path.suffix == ".json":
        path.write_text(json.dumps({k: np.asarray(v).tolist() for k, v in values.items()}, indent=1) + "\n")
        return path
    if path.suffix != ".npz":
        path = path.with_name(path.name + ".npz")
    np.savez(path, **values)
    return path
