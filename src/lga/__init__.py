"""lga: multi-agent goal-conditioned imitation learning with Latent Goal Allocation."""

__version__ = "0.1.0"
