"""dell-rl: lifelong imitation learning of driving (DeLL) on highway-env with TorchRL."""

__version__ = "0.1.0"

from dell_rl.envs.registration import register_all as _register_all  # noqa: E402

_register_all()
