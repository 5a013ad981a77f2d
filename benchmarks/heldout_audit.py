"""Can one episode's labels be read off a decoder that never saw it? Measurement only (run on
demand), on data with hidden labels and a trained lga run:

    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/heldout_audit.py RUN --data D.npz --folds 5
    OMP_NUM_THREADS=1 .venv/bin/python benchmarks/heldout_audit.py RUN --data D.npz --folds 5 --fit-on truth

The episodes are split into folds (episode e in fold e mod F). For each fold, the oracle's decoder
is fitted on the other folds, labelled by lga's own λ (argmax per step; `--fit-on lga`, what an
audit inside EM could do) or by the hidden labels (`--fit-on truth`, the best any such audit
could do), and every whole-episode assignment (one goal per agent, each of the K! maps) of the
held-out fold is scored by its log-likelihood under it. Printed: each episode where the
held-out reading, lga's reading (each agent's most frequent label) and the truth do not all
agree, with the held-out margin in nats (best map minus the next), then the counts.
"""

from __future__ import annotations

import argparse
import itertools
import os

import numpy as np
import torch

import lga
from lga.data.dataset import Demonstrations
from lga.methods.base import TrainingData, log_likelihood


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("run", help="a trained lga run folder")
    parser.add_argument("--data", required=True, help="its dataset, with hidden labels")
    parser.add_argument("--folds", type=int, default=5)
    parser.add_argument("--fit-on", choices=("lga", "truth"), default="lga")
    parser.add_argument("--seed", type=int, default=0, help="the held-out decoders' training seed")
    args = parser.parse_args()
    torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

    demos = Demonstrations.load(args.data)
    arr = demos.arrays()
    truth = arr["assignments"]  # [M, H, N]
    lam = lga.infer(lga.load(args.run), demos)  # [M, H, N, K]
    m, h, n, k = lam.shape
    read = lam.argmax(-1)  # lga's labels  [M, H, N]
    fit_labels = truth if args.fit_on == "truth" else read
    maps = list(itertools.permutations(range(k), n))

    def part(episodes: list[int], labels: np.ndarray) -> Demonstrations:
        return Demonstrations.from_arrays(arr["observations"][episodes], arr["actions"][episodes],
                                          arr["goals"][episodes], assignments=labels[episodes],
                                          positions=arr["positions"][episodes])

    fixed = broken = shared = 0
    for fold in range(args.folds):
        held = [e for e in range(m) if e % args.folds == fold]
        rest = [e for e in range(m) if e % args.folds != fold]
        model = lga.train(part(rest, fit_labels), "oracle", seed=args.seed).model
        data = TrainingData.from_demonstrations(part(held, truth), next(model.parameters()).device, None)
        log_lik = log_likelihood(model, data).view(len(held), h, n, k).numpy()  # [M_held, H, N, K]
        for j, e in enumerate(held):
            score = np.array([sum(log_lik[j, :, i, g[i]].sum() for i in range(n)) for g in maps])  # [K!]
            heldout = maps[int(score.argmax())]
            own = tuple(int(np.bincount(read[e, :, i], minlength=k).argmax()) for i in range(n))
            true = tuple(int(g) for g in truth[e, 0])
            if heldout == own == true:
                continue
            margin = np.sort(score)[-1] - np.sort(score)[-2]
            print(f"episode {e}: truth {true}, lga {own}, held-out {heldout} (margin {margin:.1f} nats)")
            fixed += heldout == true != own
            broken += own == true != heldout
            shared += heldout == own != true
    print(f"{args.data}: held-out right where lga is wrong {fixed}, wrong where lga is right {broken}, "
          f"wrong with lga {shared} (of {m} episodes, {args.folds} folds, fitted on {args.fit_on})")


if __name__ == "__main__":
    main()
