"""The torch files of a run folder, checkpoint.pt and model.pt: written atomically with Ctrl-C
held, read with `weights_only=True` after their zip directory is checked, and validated entry by
entry, so a damaged or hand-edited file is an InputError naming it.
"""

from __future__ import annotations

import pickle
import zipfile
from pathlib import Path
from typing import Any

import torch

from lga.data.reader import check_zip_directory, gib
from lga.errors import InputError
from lga.io import atomic_write, interrupts_deferred
from lga.models import GaussianPolicy

RETRAIN = "retrain the run (lga train ... --force)"
MAX_CHECKPOINT_BYTES = 4 * 1024**3


MAX_CHECKPOINT_ENTRIES = 10_000


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """torch.save `state` to `path` atomically (a kill leaves the old file or the new one).

    Args:
        path: the file (RUN/checkpoint.pt, RUN/model.pt).
        state: tensors, numbers, strings, lists and dicts of them (what weights_only loads).
    """
    with atomic_write(path) as f, interrupts_deferred():  # Ctrl-C drops the write, as a kill would
        try:
            torch.save(state, f)
        except RuntimeError as e:
            # torch's zip writer reports a failed write (a full disk, a file size limit) as a
            # RuntimeError; the OSError it came from names the errno the CLI explains.
            cause = e.__context__
            if isinstance(cause, OSError):
                raise cause from None
            raise


def _load_torch_file(path: Path, what: str) -> dict[str, Any]:
    """torch.load(weights_only=True) of a file whose zip directory was checked first: at most
    MAX_CHECKPOINT_BYTES, stored entries only (torch writes no compressed ones), so what it
    holds can be no larger than the file.
    """
    fix = RETRAIN
    if not path.exists():
        raise InputError(f"{path}: {what} not found; train the run first (lga train --out ...)")
    if not path.is_file():
        raise InputError(f"{path}: not a regular file; {fix}")
    size = path.stat().st_size
    if size > MAX_CHECKPOINT_BYTES:
        raise InputError(f"{path}: {gib(size)} is over the {gib(MAX_CHECKPOINT_BYTES)} a {what} may take")
    try:
        with open(path, "rb") as fp:
            check_zip_directory(fp, size, f"{path}: corrupt checkpoint", fix, MAX_CHECKPOINT_ENTRIES)
            with zipfile.ZipFile(fp) as zf:
                infos = zf.infolist()
            if any(i.compress_type != zipfile.ZIP_STORED for i in infos) or \
                    sum(i.file_size for i in infos) > size:
                raise InputError(f"{path}: not a {what} written by torch (compressed entries); {fix}")
            fp.seek(0)
            state = torch.load(fp, map_location="cpu", weights_only=True)
    except InputError:
        raise
    except pickle.UnpicklingError:
        raise InputError(f"{path}: holds objects other than tensors and numbers, which lga does not "
                         f"load (weights_only); {fix}") from None
    except Exception as e:  # torch and zipfile raise many types for a damaged file
        raise InputError(f"{path}: corrupt checkpoint ({type(e).__name__}); {fix}") from None
    if not isinstance(state, dict):
        raise InputError(f"{path}: not an lga {what}; {fix}")
    return state


def _require_state(path: Path, state: dict[str, Any], types: dict[str, type | tuple[type, ...]],
                   what: str, hint: str) -> None:
    missing = [k for k in types if k not in state]
    if missing:
        raise InputError(f"{path}: not an lga {what} (no {', '.join(missing)}){hint}; {RETRAIN}")
    for key, kind in types.items():
        if not isinstance(state[key], kind) or isinstance(state[key], bool):
            raise InputError(f"{path}: {key} is a {type(state[key]).__name__}, not what a {what} holds; "
                             f"{RETRAIN}")


def load_checkpoint(path: Path) -> dict[str, Any]:
    """A training checkpoint (model, optimiser, RNG, method state, metrics), checked for its keys.

    Args:
        path: RUN/checkpoint.pt.

    Returns:
        The state dict: iteration, model, optimizer, generator, method, metrics and argmax
        ([T, N] integer tensor, or absent / None).

    Raises:
        InputError: missing, over the size limit, damaged, holding non-tensor objects, or
            lacking a key or holding one of the wrong type (a model.pt is named as such).
    """
    state = _load_torch_file(path, "checkpoint")
    swapped = " (it looks like a model.pt)" if "in_dim" in state else ""
    _require_state(path, state, {"iteration": int, "model": dict, "optimizer": dict,
                                 "generator": torch.Tensor, "method": dict, "metrics": list},
                   "checkpoint", swapped)
    rows_ok = all(isinstance(r, dict) and {"seconds", "changed"} <= set(r) and all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in r.values()) for r in state["metrics"])
    if state["iteration"] < 0 or not rows_ok:
        raise InputError(f"{path}: damaged checkpoint (iteration or metrics); {RETRAIN}")
    argmax = state.get("argmax")
    if argmax is not None and not (isinstance(argmax, torch.Tensor) and argmax.ndim == 2
                                   and not argmax.is_floating_point()):
        raise InputError(f"{path}: damaged checkpoint (argmax); {RETRAIN}")
    return state


def load_model_state(path: Path) -> dict[str, Any]:
    """A finished model's weights and input width, checked for its keys.

    Args:
        path: RUN/model.pt.

    Returns:
        The state dict: model, in_dim, and where saved, method and decoder.

    Raises:
        InputError: missing, damaged, or lacking a key (a checkpoint.pt is named as such).
    """
    state = _load_torch_file(path, "model")
    swapped = " (it looks like a checkpoint.pt)" if "optimizer" in state else ""
    _require_state(path, state, {"model": dict, "in_dim": int}, "model", swapped)
    if not isinstance(state.get("method", {}), dict):
        raise InputError(f"{path}: the method state is a {type(state['method']).__name__}, not what a "
                         f"model holds; {RETRAIN}")
    return state


def save_model(path: Path, model: GaussianPolicy, method_state: dict[str, Any] | None = None,
               em_decoder: GaussianPolicy | None = None) -> None:
    """RUN/model.pt: the decoder, and the method's learned state (e.g. lga's switch rate), so
    inference on new data uses what training learned.

    Args:
        path: the file (RUN/model.pt).
        model: the trained decoder (the acting policy), saved with its DecoderSpec (so a run on
            data of any layout loads; model.pt files from before the spec was saved hold lga's
            own layout).
        method_state: the method's state_dict; None: {}.
        em_decoder: EM's last decoder, where the final fit refitted the acting policy (lambda is
            inferred under it); None: none saved.
    """
    state: dict[str, Any] = {"model": model.state_dict(), "in_dim": model.in_dim,
                             "method": method_state or {}, "decoder": model.spec.to_dict()}
    if em_decoder is not None:
        state["em_decoder"] = em_decoder.state_dict()
    save_checkpoint(path, state)


def check_finite(model: torch.nn.Module, where: str) -> None:
    """Refuse a decoder with a NaN or infinite weight: every action and score it gives is NaN.

    Args:
        model: the decoder.
        where: what it is, for the message ("RUN r: model.pt").

    Raises:
        InputError: naming the first non-finite parameter.
    """
    for name, p in model.named_parameters():
        if not bool(torch.isfinite(p).all()):
            raise InputError(f"{where}: weight {name} holds NaN or infinite values (training diverged, or "
                             "the file was damaged); retrain the run, e.g. with a smaller --lr")
