"""Offline dataset conversion: task storage ⇄ MCAP, task storage ⇄ Minari, NPZ episodes → task storage.

A thin program over :mod:`dell_rl.data.mcap_io`, :mod:`dell_rl.data.minari_io` and
:mod:`dell_rl.data.npz_io`, the same functions as ``dell data export-mcap / import-mcap /
export-minari / import-minari / import-npz``::

    python tools/convert.py export-mcap data/highway/Merge logs/Merge
    python tools/convert.py import-mcap logs/Merge data/copy/Merge
    python tools/convert.py import-npz my_logs/ data/mine/Merge --ability Merge
    python tools/convert.py export-minari data/highway/Merge datasets/
    python tools/convert.py import-minari datasets/dell-merge-v0 data/copy/Merge --ability Merge
"""

import sys

from dell_rl.cli import main

if __name__ == "__main__":
    sys.exit(main(["data", *sys.argv[1:]]))
