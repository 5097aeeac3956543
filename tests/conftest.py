"""Project-wide test settings.

Small torch ops on this 2-core machine run much slower on two threads when the other core is
busy (measured up to 30x), so tests use one intra-op thread unless told otherwise. Set before
any test imports torch.

``XDG_CONFIG_HOME`` points at a fresh temporary folder for the whole run (and the processes the
tests start), so a gateway that makes its API key file (``services.gateway.auth``) never writes
into the user's ``~/.config``, and no key left there by a real gateway leaks into a test.
"""

import os
import tempfile

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MKL_NUM_THREADS", "1")
os.environ["XDG_CONFIG_HOME"] = tempfile.mkdtemp(prefix="dgp-test-config-")
