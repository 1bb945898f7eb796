"""Shared settings of the collector tests: a small observation so episodes are cheap."""

import json

SMALL = {"observation": {"bev_size": 16, "max_objects": 4}}
SMALL_JSON = json.dumps(SMALL)
