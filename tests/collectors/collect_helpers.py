"""Shared settings of the collector tests: a small observation so episodes are cheap."""

import json
import subprocess
import sys

SMALL = {"observation": {"bev_size": 16, "max_objects": 4}}


def dell(*args: str, **kw) -> subprocess.CompletedProcess:
    """Run ``python -m dell_rl.cli ARGS`` (the ``dell`` command) in a subprocess."""
    return subprocess.run([sys.executable, "-m", "dell_rl.cli", *args], capture_output=True,
                          text=True, timeout=240, **kw)


def dell_popen(*args: str) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "dell_rl.cli", *args],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


SMALL_JSON = json.dumps(SMALL)
