"""TSDF fusion + marching cubes against the exact static geometry of a synthetic room."""

import os

import numpy as np
import pytest
import trimesh

from rosejax.data.synthetic import generate
from rosejax.errors import InputError
from rosejax.eval import recon_metrics
from rosejax.backend.mesh import tsdf_fusion
from rosejax.raster import native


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
    whole = tsdf_fusion(s.depth, s.c2w, s.K, 0.06, colors=s.rgb, chunk_voxels=10**9, native=False)
    for chunk in (1000, 4097):
        m = tsdf_fusion(s.depth, s.c2w, s.K, 0.06, colors=s.rgb, chunk_voxels=chunk, native=False)
        assert len(m.faces) > 100
        np.testing.assert_array_equal(m.vertices, whole.vertices)
        np.testing.assert_array_equal(m.faces, whole.faces)
        np.testing.assert_array_equal(m.visual.vertex_colors, whole.visual.vertex_colors)


@pytest.mark.skipif(not native.available(), reason="the native kernel is not available (not built, or ROSEJAX_NATIVE=0)")
def test_native_fusion_is_the_reference_bit_for_bit():
    """The C kernel (OpenMP over voxels) and the numpy loop give the same mesh, bit for bit:
    vertices, faces and colours, with and without colours, on any thread count."""
    s = generate("static", frames=6, size=(64, 48))
    valid = np.ones(s.depth.shape, bool)
    valid[:, :10] = False  # pixels left out of the fusion
    for colors in (None, s.rgb, s.rgb.astype(np.float32) / 255.0):
        ref = tsdf_fusion(s.depth, s.c2w, s.K, 0.03, colors=colors, valid=valid, native=False)
        assert len(ref.faces) > 1000
        for threads in (1, 2):
            native.set_threads(threads)
            m = tsdf_fusion(s.depth, s.c2w, s.K, 0.03, colors=colors, valid=valid, native=True)
            np.testing.assert_array_equal(m.vertices, ref.vertices)
            np.testing.assert_array_equal(m.faces, ref.faces)
            if colors is not None:
                np.testing.assert_array_equal(m.visual.vertex_colors, ref.visual.vertex_colors)
    native.set_threads(os.cpu_count() or 1)
