"""``jaxvs serve`` is quiet at its default level: no line per request and none of jax's own INFO
lines; ``--verbose`` shows the bridge's line per request (and still not jax's)."""

import subprocess
import sys

import pytest

_SCRIPT = """
import logging, sys
from jaxvs import bridge_cli
bridge_cli.configure_logging(sys.argv[1] == "verbose")
logging.getLogger("jaxvs.bridge").info("ping: ok")
logging.getLogger("jax._src.xla_bridge").info("Unable to initialize backend 'tpu'")
logging.getLogger("jaxvs.bridge").warning("reply dropped")
"""


@pytest.mark.parametrize("level, shown", [("default", []), ("verbose", ["ping: ok"])])
def test_serve_logs_requests_only_when_verbose_and_never_jaxs_info(level, shown):
    r = subprocess.run([sys.executable, "-c", _SCRIPT, level], capture_output=True, text=True,
                       timeout=60)  # fmt: skip
    assert r.returncode == 0, r.stderr
    lines = [line.split(":", 2)[-1] for line in r.stderr.splitlines()]
    assert lines == shown + ["reply dropped"]
