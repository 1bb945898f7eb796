"""dell-rl: lifelong imitation learning of driving (DeLL) on highway-env with TorchRL."""

__version__ = "0.1.0"
