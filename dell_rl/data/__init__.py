"""Ground floor: the TensorDict key contract, specs, task storages and dataset I/O."""

from dell_rl.data import keys
from dell_rl.data.keys import ABILITIES, CONTRACT_VERSION, ObservationSpec, task_id

__all__ = ["ABILITIES", "CONTRACT_VERSION", "ObservationSpec", "keys", "task_id"]
