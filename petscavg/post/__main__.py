"""``python -m petscavg.post OUTDIR``: redo the post-processing of a finished run."""

import os
import sys

os.environ.setdefault("H5PY_ALWAYS_USE_MPI", "1")  # Debian's h5py: load its MPI build

from .postprocess import main  # noqa: E402

sys.exit(main())
