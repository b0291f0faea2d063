"""Suite-wide settings: recordings that commands write by default go to a temporary folder."""

import os
import tempfile

os.environ.setdefault("COVPHOTO_RUNS_DIR", tempfile.mkdtemp(prefix="covphoto-test-runs-"))
