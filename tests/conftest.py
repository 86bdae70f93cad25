import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
# Compiled trainers are reused across tests and by the subprocesses of the fault tests, through a
# cache of this session's own (not one left by earlier sessions and code versions: XLA aborted
# while writing executables into such a cache on a development machine).
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="gmbcd_jax_test_cache_"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "1")
