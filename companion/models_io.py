"""Model files: a small versioned JSON file per trained DT model (``config/models/*.json``).

The file carries the weights of eq. (12), the sampling period, the ranges the network was trained on,
its held-out error, the seeds and the library versions. A checksum over the weights detects corruption;
any missing field, wrong shape, non-finite number or unknown format version is a :class:`ModelFileError`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.dtmodel import NeuralDTModel

FORMAT = "auv-companion/neural-dt-model"
VERSION = 1
WEIGHT_KEYS = ("A_bar", "W_chi", "W_u", "b", "W_o", "c")
MODELS_DIR = Path(__file__).resolve().parent.parent / "config" / "models"


class ModelFileError(ValueError):
    """A model file is missing, corrupt or incompatible."""

    def __init__(self, path: str | Path, message: str) -> None:
        self.path = str(path)
        super().__init__(f"{path}: {message}")


@dataclass(frozen=True)
class ModelFile:
    """A loaded model with its metadata (everything but the weights, as stored)."""

    model: NeuralDTModel
    name: str
    meta: dict[str, Any]
    path: Path | None = None


def _checksum(weights: dict[str, Any]) -> str:
    canonical = json.dumps({k: weights[k] for k in WEIGHT_KEYS}, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def model_to_dict(model: NeuralDTModel, name: str, meta: dict[str, Any]) -> dict[str, Any]:
    weights = {k: np.asarray(getattr(model, k)).tolist() for k in WEIGHT_KEYS}
    return {
        "format": FORMAT,
        "version": VERSION,
        "name": name,
        "T": model.T,
        "hidden": model.hidden,
        "structure": "x(k+1) = A_bar x(k) + W_o tanh(W_chi chi + W_u u + b) + c, "
        "chi = (psi, u, v, w, r) with psi wrapped to [-pi, pi), u = tau + d",
        "meta": meta,
        "weights": weights,
        "sha256": _checksum(weights),
    }


def save_model(path: str | Path, model: NeuralDTModel, name: str, meta: dict[str, Any]) -> None:
    """Write atomically (temporary file, then rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(model_to_dict(model, name, meta), indent=1)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text + "\n")
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_model(path: str | Path) -> ModelFile:
    """Load and check a model file."""
    path = Path(path)
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError:
        raise ModelFileError(path, "file not found") from None
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ModelFileError(path, f"not a valid model file (JSON): {exc}") from exc
    except RecursionError:
        raise ModelFileError(path, "not a valid model file (JSON): nested too deeply") from None
    except OSError as exc:  # a directory, no permission, an I/O error
        raise ModelFileError(path, f"cannot read it: {exc.strerror or exc}") from None
    return model_from_dict(data, path)


def model_from_dict(data: Any, path: str | Path = "<model>") -> ModelFile:
    if not isinstance(data, dict):
        raise ModelFileError(path, "not a model file (top level is not an object)")
    if data.get("format") != FORMAT:
        raise ModelFileError(path, f"not a model file of this project (format {data.get('format')!r})")
    if data.get("version") != VERSION:
        raise ModelFileError(path, f"incompatible model file version {data.get('version')!r}; "
                                   f"this build reads {VERSION}")
    for key in ("name", "T", "hidden", "weights", "sha256", "meta"):
        if key not in data:
            raise ModelFileError(path, f"missing field {key!r}")
    weights = data["weights"]
    if not isinstance(weights, dict) or any(k not in weights for k in WEIGHT_KEYS):
        raise ModelFileError(path, f"weights must hold {', '.join(WEIGHT_KEYS)}")
    if _checksum(weights) != data["sha256"]:
        raise ModelFileError(path, "checksum mismatch: the weights are corrupt or were edited")
    T = data["T"]
    if isinstance(T, bool) or not isinstance(T, (int, float)) or not 0 < T < math.inf:
        raise ModelFileError(path, f"T must be a positive finite number, got {T!r}")
    hidden = data["hidden"]
    if isinstance(hidden, bool) or not isinstance(hidden, int):
        raise ModelFileError(path, f"hidden must be an integer, got {hidden!r}")
    if not isinstance(data["name"], str) or not isinstance(data["meta"], dict):
        raise ModelFileError(path, "name must be a string and meta an object")
    try:
        arrays = {k: np.asarray(weights[k], dtype=float) for k in WEIGHT_KEYS}
        for k, arr in arrays.items():  # b and c are vectors, the others matrices ("b": true is 0-D)
            if arr.ndim != (1 if k in ("b", "c") else 2):
                raise ValueError(f"{k} has shape {arr.shape}: expected a {'vector' if k in ('b', 'c') else 'matrix'}")
        model = NeuralDTModel(T=float(T), **arrays)
    except (TypeError, ValueError, OverflowError) as exc:
        raise ModelFileError(path, f"bad weights: {exc}") from exc
    if model.hidden != data["hidden"]:
        raise ModelFileError(path, f"hidden = {data['hidden']} but the weights have {model.hidden} neurons")
    return ModelFile(model=model, name=str(data["name"]), meta=dict(data["meta"]), path=Path(path))


def resolve_model_path(name_or_path: str) -> Path:
    """``nn1`` -> ``config/models/nn1.json``; a path is returned as given."""
    candidate = Path(name_or_path)
    if candidate.suffix == ".json" or candidate.exists():
        return candidate
    path = MODELS_DIR / f"{name_or_path}.json"
    if not path.exists():
        known = sorted(p.stem for p in MODELS_DIR.glob("*.json"))
        raise ModelFileError(path, f"no model named {name_or_path!r}; known: {', '.join(known) or 'none'}")
    return path
