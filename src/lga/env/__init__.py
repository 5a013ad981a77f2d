"""The environment: the physics as a readable torch reference (`physics`) and its compiled CPU
fast path (`kernels`, `fast`), the batched env that runs either (`navenv`), goal dynamics
(`scenarios`), assignments given from outside (`schedules`), arena factories (`arenas`), what a
policy reads (`policy_inputs`), image views (`images`), the scripted expert (`expert`),
whole-episode rollouts (`rollout`) and the PettingZoo adapter (`pettingzoo`).
"""
