"""Integration: the C++ ViSP client (examples/visp_client) servoes against ``jaxvs serve``.

Runs when Debian's ViSP, libzmq and nlohmann-json development packages are installed, or when
``JAXVS_VISP=1`` (then it ``apt-get install``s them first, a few hundred packages, so it is
opt-in). Otherwise it skips and says why. The build uses ``nice -n 10``.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from helpers import require_visp
from test_bridge_protocol import start_server, stop_server

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SOURCE = ROOT / "examples" / "visp_client"
PACKAGES = ["libvisp-dev", "libzmq3-dev", "nlohmann-json3-dev", "pkg-config", "cmake", "g++"]
HEADERS = ["/usr/include/zmq.h", "/usr/include/nlohmann/json.hpp"]
TOOLS = ("cmake", "g++", "pkg-config")


@pytest.fixture(scope="module")
def visp_client(tmp_path_factory):
    require_visp(PACKAGES, HEADERS, TOOLS, "ViSP client build")
    build = tmp_path_factory.mktemp("visp_build")
    for cmd in (
        [
            "nice",
            "-n",
            "10",
            "cmake",
            "-S",
            str(SOURCE),
            "-B",
            str(build),
            "-DCMAKE_BUILD_TYPE=Release",
        ],
        ["nice", "-n", "10", "cmake", "--build", str(build)],
    ):
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
        assert out.returncode == 0, out.stdout[-2000:] + out.stderr[-2000:]
    return build / "visp_client"


@pytest.fixture(scope="module")
def server(visp_client):
    proc, endpoint = start_server("--object", "gear", "--method", "ekf")
    yield endpoint
    stop_server(proc)


def _run(visp_client, endpoint, *args):
    out = subprocess.run(
        [str(visp_client), "--endpoint", endpoint, "--frames", "900", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )
    m = re.search(r"final pose error.*: translation ([\d.]+) mm, rotation ([\d.]+) deg", out.stdout)
    assert m, out.stdout + out.stderr
    return out, float(m.group(1)), float(m.group(2))


def test_visp_client_servoes_to_the_desired_pose(visp_client, server):
    out, te, re_deg = _run(visp_client, server)
    assert out.returncode == 0, out.stdout + out.stderr
    assert te < 1.0 and re_deg < 0.5
    assert "(converged)" in out.stdout and "replies not ok: 0" in out.stdout


def test_visp_client_teaches_the_server_and_servoes_to_the_shown_pose(visp_client, server):
    # 4 cm to the side, tilted 0.2 rad. Ten teach frames at 0.5 px fix the pose to about
    # 0.25 deg (median; the weak direction of a 5-cm part's PnP), about 1 mm of camera
    # position at 17 cm; the servo then ends where the teach put it.
    out, te, re_deg = _run(
        visp_client, server, "--teach", "0.04", "0", "0.02", "0", "0.2", "0",
        "--tolerance-mm", "3", "--tolerance-deg", "1",
    )  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "taught T_cdo from 10 frames" in out.stdout and "against the shown pose" in out.stdout
    assert te < 3.0 and re_deg < 1.0
    assert "(converged)" in out.stdout and "replies not ok: 0" in out.stdout
