"""Project-wide test settings.

Small torch ops on this 2-core machine run much slower on two threads when the other core is
busy (measured up to 30x), so tests use one intra-op thread unless told otherwise. Set before
any test imports torch.
"""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
