"""3DGS-standard PLY: field order and conventions, round trips, bad files."""

import numpy as np
import pytest

from rosejax.core.constants import SH_C0
from rosejax.errors import InputError
from rosejax.io.ply import read_gaussians_ply, write_gaussians_ply
from tests.helpers import random_gaussians

FIELDS = "x y z nx ny nz f_dc_0 f_dc_1 f_dc_2 opacity scale_0 scale_1 scale_2 rot_0 rot_1 rot_2 rot_3".split()


def _header(path):
    with open(path, "rb") as f:
        head = f.read(4096).split(b"end_header")[0].decode()
    return [line.split()[-1] for line in head.splitlines() if line.startswith("property")], head


@pytest.mark.parametrize("d", [1, 16])
def test_round_trip(tmp_path, d):
    g = random_gaussians(50, seed=d, d=d)
    path = tmp_path / "g.ply"
    write_gaussians_ply(path, g)
    names, head = _header(path)
    assert "format binary_little_endian 1.0" in head and "element vertex 50" in head
    assert names == FIELDS + [f"sem_{i}" for i in range(d)]
    back = read_gaussians_ply(path)
    for name in ("means", "log_scales", "quats", "opacity_logits", "features"):
        np.testing.assert_array_equal(np.asarray(getattr(back, name)), np.asarray(getattr(g, name)), err_msg=name)
    # colours pass through the SH constant; float32 f_dc near +-1.77 has a coarser grid than a
    # colour near 0, so the colour comes back within half an f_dc ulp times SH_C0 (< 4e-8)
    np.testing.assert_allclose(np.asarray(back.colors), np.asarray(g.colors), rtol=0, atol=4e-8)
    # and a second trip is byte-identical
    write_gaussians_ply(tmp_path / "g2.ply", back)
    write_gaussians_ply(tmp_path / "g3.ply", read_gaussians_ply(tmp_path / "g2.ply"))
    assert (tmp_path / "g2.ply").read_bytes() == (tmp_path / "g3.ply").read_bytes()


def test_conventions_as_3dgs_readers_see_them(tmp_path):
    g = random_gaussians(5, seed=3)
    path = tmp_path / "g.ply"
    write_gaussians_ply(path, g)
    names, head = _header(path)
    raw = np.frombuffer(path.read_bytes()[len(head) + len("end_header\n"):], dtype=[(k, "<f4") for k in names])
    np.testing.assert_allclose(raw["f_dc_0"] * SH_C0 + 0.5, np.asarray(g.colors[:, 0]), atol=1e-6)
    np.testing.assert_array_equal(raw["opacity"], np.asarray(g.opacity_logits))  # logit
    np.testing.assert_array_equal(raw["scale_1"], np.asarray(g.log_scales[:, 1]))  # log scale
    np.testing.assert_array_equal(raw["rot_0"], np.asarray(g.quats[:, 0]))  # w first
    assert not np.any(raw["nx"])


def test_bad_files(tmp_path):
    with pytest.raises(InputError, match="cannot read"):
        read_gaussians_ply(tmp_path / "missing.ply")
    bad = tmp_path / "bad.ply"
    bad.write_bytes(b"not a ply\n")
    with pytest.raises(InputError, match="not a PLY"):
        read_gaussians_ply(bad)
    write_gaussians_ply(bad, random_gaussians(4))
    bad.write_bytes(bad.read_bytes()[:-10])
    with pytest.raises(InputError, match="truncated"):
        read_gaussians_ply(bad)
    ascii_ply = tmp_path / "a.ply"
    ascii_ply.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nend_header\n")
    with pytest.raises(InputError, match="not supported"):
        read_gaussians_ply(ascii_ply)
