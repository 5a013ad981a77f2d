"""The environment: the navigation task's physics (`navenv`, with the compiled fast path in
`kernels`), goal dynamics (`scenarios`), image views (`images`), the scripted expert (`expert`),
whole-episode rollouts (`rollout`) and the PettingZoo adapter (`pettingzoo`).
"""
