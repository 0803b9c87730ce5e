"""The scanned-style test mesh (jaxpt.io.obj.displaced_icosphere): closed, outward, very uneven."""

import numpy as np

from jaxpt.io.obj import displaced_icosphere, icosphere, triangle_areas, vertex_normals


def _directed_edges(faces):
    return np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])


def test_watertight_and_consistently_wound():
    m = displaced_icosphere(4, radius=0.5)
    e = _directed_edges(m.faces)
    # every directed edge once, and its reverse present: each edge joins exactly two faces,
    # wound oppositely (a closed, orientable surface)
    assert len(np.unique(e, axis=0)) == len(e)
    fwd = {tuple(x) for x in e.tolist()}
    assert all((b, a) in fwd for a, b in fwd)
    # Euler characteristic of a sphere
    assert len(m.vertices) - len(e) // 2 + len(m.faces) == 2


def test_outward_star_shaped_and_bounded():
    m = displaced_icosphere(4, radius=0.5, amplitude=0.15)
    t = m.triangles
    n = np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0])
    # no fold-over: every face faces away from the centre, so the surface cannot cross itself
    assert np.all(np.einsum("ij,ij->i", n, t.mean(axis=1)) > 0)
    r = np.linalg.norm(m.vertices, axis=1)
    assert r.max() <= 0.5 + 1e-12 and r.min() >= 0.5 * (1 - 0.15) - 1e-12
    assert np.allclose(np.linalg.norm(m.normals, axis=1), 1.0)
    assert np.all(np.einsum("ij,ij->i", m.normals, m.vertices) > 0)


def test_triangle_areas_very_uneven_where_the_icosphere_is_not():
    areas = triangle_areas(displaced_icosphere(4, radius=0.5, pole_ratio=3000.0))
    uniform = triangle_areas(icosphere(4, radius=0.5))
    assert areas.max() / areas.min() > 1000
    assert uniform.max() / uniform.min() < 2
    # the same seed gives the same mesh
    a, b = displaced_icosphere(3, seed=5), displaced_icosphere(3, seed=5)
    assert np.array_equal(a.vertices, b.vertices)
    assert not np.array_equal(a.vertices, displaced_icosphere(3, seed=6).vertices)


def test_vertex_normals_of_a_sphere_point_outward():
    m = icosphere(3)
    n = vertex_normals(m.vertices, m.faces)
    assert np.allclose(n, m.vertices, atol=2e-2)  # area weights: off radial where valences differ
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
