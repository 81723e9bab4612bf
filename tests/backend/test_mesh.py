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


def test_fusion_in_voxel_chunks_is_the_same_mesh():
    """The volume is fused a chunk of voxels at a time (bounded temporaries): any chunk size gives
    the same mesh, bit for bit, as one chunk holding the whole volume."""
    s = generate("static", frames=6, size=(64, 48))
    whole = tsdf_fusion(s.depth, s.c2w, s.K, 0.06, colors=s.rgb, chunk_voxels=10**9)
    for chunk in (1000, 4097):
        m = tsdf_fusion(s.depth, s.c2w, s.K, 0.06, colors=s.rgb, chunk_voxels=chunk)
        assert len(m.faces) > 100
        np.testing.assert_array_equal(m.vertices, whole.vertices)
        np.testing.assert_array_equal(m.faces, whole.faces)
        np.testing.assert_array_equal(m.visual.vertex_colors, whole.visual.vertex_colors)
