"""Suite-wide setup: temporary folders (pytest's tmp_path, tempfile) live under runs/tmp, because the nodes read
and write only under their roots (runs/ among them), and the system temp folder is none of them."""
from __future__ import annotations

import os
import tempfile

from m2s_ros.core.paths import REPO_ROOT

_TMP = REPO_ROOT / "runs" / "tmp"
_TMP.mkdir(parents=True, exist_ok=True)
os.environ["TMPDIR"] = str(_TMP)  # node processes the tests start inherit it
tempfile.tempdir = str(_TMP)
