"""TSDF fusion + marching cubes against the exact static geometry of a synthetic room."""

import numpy as np
import pytest
import trimesh

from rosejax.data.synthetic import generate
from rosejax.errors import InputError
from rosejax.eval import recon_metrics
from rosejax.backend.mesh import tsdf_fusion


def test_fused_mesh_matches_the_room():
    s = generate("static", frames=12, size=(128, 96))
    mesh = tsdf_fusion(s.depth[::2], s.c2w[::2], s.K, 0.04, colors=s.rgb[::2])
    assert mesh.vertex_normals.shape == mesh.vertices.shape and len(mesh.faces) > 1000
    pts = trimesh.sample.sample_surface(mesh, 50_000, seed=0)[0]
    r = recon_metrics(s.static_points, pts)
    # 4 cm voxels: the surface is found to about a voxel, and almost all of it is recovered
    assert r.accuracy_cm < 3.5 and r.completion_cm < 2.0 and r.completion_ratio_pct > 95.0


def test_masked_pixels_are_not_fused():
    s = generate("static", frames=4, size=(64, 48))
    with pytest.raises(InputError, match="no valid depth"):
        tsdf_fusion(s.depth, s.c2w, s.K, 0.05, valid=np.zeros(s.depth.shape, bool))
    with pytest.raises(InputError, match="voxel_size"):
        tsdf_fusion(s.depth, s.c2w, s.K, 0.0)
