"""covrl: coverage path planning with actor-critic deep RL over a Zenoh-split simulator and trainer."""

__version__ = "0.1.0"
