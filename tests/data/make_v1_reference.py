"""How tests/data/v1_seed7.npz and v1_seed7_reference.json were made: with the format-1 code of
commit a58024e (branch faults) on the path, `PYTHONPATH=<that checkout>/src python
tests/data/make_v1_reference.py tests/data/v1_seed7.npz tests/data/v1_seed7_reference.json`.
tests/test_data_v2.py checks that this lga loads the file and trains on it exactly as that code did
(its `reference_config` spells out the defaults of that day's preset).
"""

import json
import sys
from dataclasses import replace

import torch

from lga.config import ModelConfig, preset_config
from lga.data.dataset import Demonstrations
from lga.data.format import checksum
from lga.data.generate import generate_demonstrations
from lga.trainer import train

torch.set_num_threads(1)
generate_demonstrations(24, seed=7).save(sys.argv[1])
back = Demonstrations.load(sys.argv[1])
out = {"sha256_unlabeled": checksum(back.unlabeled().arrays()), "sha256": checksum(back.arrays())}
for method in ("lga", "bc", "oracle", "hard-em"):
    cfg = replace(preset_config(method), iterations=3, max_iterations=None, steps_per_iteration=20,
                  model=ModelConfig(hidden=32))
    r = train(back, cfg)
    h = torch.cat([p.detach().flatten() for p in r.model.parameters()])
    out[method] = {"objective": [m["objective"] for m in r.metrics],
                   "log_evidence": [m["log_evidence"] for m in r.metrics],
                   "weights_sum": float(h.double().sum()), "weights_abs": float(h.double().abs().sum())}
json.dump(out, open(sys.argv[2], "w"), indent=1, sort_keys=True)
