"""The command line of the programs in ``collectors/``: a YAML config, ``--set`` overrides.

Example:
    >>> import tempfile, yaml
    >>> from pathlib import Path
    >>> from dell_rl.collectors.program import program_config
    >>> path = Path(tempfile.mkdtemp()) / "expert.yaml"
    >>> _ = path.write_text(yaml.safe_dump({"workers": 2, "env": {}}))
    >>> cfg = program_config("Expert rollouts.", path, ["--set", "workers=1", "--set", "env.observation.bev_size=32"])
    >>> cfg["workers"], cfg["env"]
    (1, {'observation': {'bev_size': 32}})
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import yaml

from dell_rl.data.overrides import apply_overrides

__all__ = ["program_config"]


def program_config(description: str, default: Path, argv: Sequence[str] | None = None) -> dict:
    """The program's config: ``--config`` (default ``default``) with the ``--set KEY=VALUE``
    overrides of ``argv`` (default the command line); a bad override is a usage error."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--config", type=Path, default=default, metavar="YAML",
                   help=f"the program's config (default {default})")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a config value (YAML), repeatable: --set workers=1 "
                        "--set env.observation.bev_size=32")
    args = p.parse_args(argv)
    cfg = yaml.safe_load(args.config.read_text()) or {}
    try:
        return apply_overrides(cfg, args.set)
    except ValueError as err:
        p.error(f"{err} ({args.config})")
