"""What a trained run says about a dataset: the library form of `lga infer`."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lga.config import Posterior
from lga.data.dataset import Demonstrations
from lga.errors import InputError
from lga.methods import inferred_assignment
from lga.options import apply
from lga.runs import Run, check_data_fits, load_run


def infer(run: str | Path | Run, demos: Demonstrations, posterior: Posterior | None = None) -> np.ndarray:
    """The goal weights a trained run gives each (episode, step, agent): lga's posterior
    lambda (or the method's own assignment), from the unlabelled data.

    Args:
        run: a finished run folder (`lga train --out`), or a `Run` from `lga.runs.load_run`.
        demos: the demonstrations to explain, with the run's N and K.
        posterior: for lga runs, another posterior than the run's ("chain", "episode", "step").

    Returns:
        lambda [M, H, N, K] float, rows summing to one; its argmax over K is the inferred goal.
    """
    loaded = run if isinstance(run, Run) else load_run(run)
    cfg = loaded.config
    if posterior is not None:
        if cfg.method != "lga":
            raise InputError(f"posterior: only lga has a posterior; this run is {cfg.method}")
        cfg = apply(cfg, {"posterior": posterior})
    check_data_fits(loaded.info, demos)
    return inferred_assignment(loaded.model, cfg, demos, loaded.method_state)
