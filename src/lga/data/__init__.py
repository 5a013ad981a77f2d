"""Demonstrations: the dataset and its file format (`dataset`), expert data from lga's env
(`generate`), from any PettingZoo env (`record`, with mpe2's spread in `spread`), and exchange
with Minari and flat per-agent trajectories (`exchange`).
"""
