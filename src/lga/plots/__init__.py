"""Figures, drawn headless: the paper's (`paper`), those of dynamic goals (`dynamic`), all of a
results folder (`figures.plot_all`), GIFs of a rollout (`render`); what they read and compute in
`analysis`, their look in `style`.
"""
