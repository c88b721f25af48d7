"""Marker print positions perturbed per episode (realism object.marker_print, issue 13):
the draw (ObjectRealism.draw), the shifted mesh of the sim (services.sim.object_assets)
and the nominal geometry the vision service keeps (models.grasp_object)."""

from __future__ import annotations

import numpy as np
import pytest

from models import grasp_object as obj
from models.realism import ObjectDraw, Realism
from services.sim import object_assets as oa


def _marker_quads(text: str) -> dict[int, np.ndarray]:
    """Marker id -> (4, 3) corners of its quad in an OBJ of ``obj_text`` (the quads after
    the box faces, in sorted id order)."""
    verts = np.array([[float(v) for v in line.split()[1:]] for line in text.splitlines()
                      if line.startswith("v ")])
    n = len(obj.MARKER_CENTRES)
    quads = verts[-4 * n:].reshape(n, 4, 3)
    return dict(zip(sorted(obj.MARKER_CENTRES), quads, strict=True))


def test_the_draw_is_per_episode_with_the_stated_tolerance_and_neutral_when_off() -> None:
    r = Realism.default()
    d = r.draw_episode(3).object
    assert len(d.marker_offsets_m) == len(obj.MARKER_CENTRES)
    assert d == r.draw_episode(3).object and d != r.draw_episode(4).object
    sigma = r.object.marker_print_sigma
    assert sigma == pytest.approx(0.3e-3)
    a = np.array([r.draw_episode(s).object.marker_offsets_m for s in range(400)])
    assert np.std(a) == pytest.approx(sigma, rel=0.1)
    assert abs(np.mean(a)) < 0.1 * sigma
    off = r.without("object.marker_print")
    assert np.all(np.array(off.draw_episode(3).object.marker_offsets_m) == 0.0)
    # the marker draw does not change the mass and friction of the same seed
    assert off.draw_episode(3).object.mass_scale == d.mass_scale
    assert off.draw_episode(3).object.friction_scale == d.friction_scale


def test_the_sim_mesh_puts_each_marker_at_its_printed_centre() -> None:
    offsets = ((0.3e-3, -0.2e-3), (-0.5e-3, 0.1e-3), (0.0, 0.4e-3), (0.2e-3, 0.2e-3))
    offsets = offsets[:len(obj.MARKER_CENTRES)] + ((0.0, 0.0),) * (
        len(obj.MARKER_CENTRES) - 4)
    nominal, shifted = _marker_quads(oa.obj_text()), _marker_quads(oa.obj_text(offsets))
    for (mid, q0), (dx, dz) in zip(sorted(nominal.items()), offsets, strict=True):
        np.testing.assert_allclose(shifted[mid] - q0, [[dx, 0.0, dz]] * 4, atol=2e-9)
        np.testing.assert_allclose(q0.mean(axis=0)[[0, 2]], obj.MARKER_CENTRES[mid],
                                   atol=1e-9)
    assert oa.printed_marker_centres(offsets)[sorted(obj.MARKER_CENTRES)[0]] == (
        pytest.approx(obj.MARKER_CENTRES[sorted(obj.MARKER_CENTRES)[0]][0] + 0.3e-3),
        pytest.approx(obj.MARKER_CENTRES[sorted(obj.MARKER_CENTRES)[0]][1] - 0.2e-3))
    # the box faces do not move; the vision model keeps the nominal corners
    n_box = 4 * 6 * len(obj.BOX_PARTS)
    v0 = [ln for ln in oa.obj_text().splitlines() if ln.startswith("v ")][:n_box]
    v1 = [ln for ln in oa.obj_text(offsets).splitlines() if ln.startswith("v ")][:n_box]
    assert v0 == v1
    for mid, corners in obj.marker_corners_object().items():
        np.testing.assert_allclose(corners.mean(axis=0)[[0, 2]], obj.MARKER_CENTRES[mid])
    with pytest.raises(ValueError):
        oa.obj_text(((0.0, 0.0),))


def test_episode_assets_nominal_or_one_folder_per_print(tmp_path) -> None:
    ideal = Realism.ideal().draw_episode(5).object
    assert oa.write_episode_assets(ideal, tmp_path) == oa.write_assets(tmp_path)
    assert oa.write_episode_assets(ObjectDraw(), tmp_path) == oa.write_assets(tmp_path)
    d5 = Realism.default().draw_episode(5).object
    mesh, texture = oa.write_episode_assets(d5, tmp_path)
    assert mesh.parent != tmp_path and mesh.parent.parent == tmp_path
    assert mesh.read_text() == oa.obj_text(d5.marker_offsets_m)
    assert texture.read_bytes() == (tmp_path / "grasp_object_atlas.png").read_bytes()
    assert oa.write_episode_assets(d5, tmp_path) == (mesh, texture)  # same print, same files
    d6 = Realism.default().draw_episode(6).object
    assert oa.write_episode_assets(d6, tmp_path)[0].parent != mesh.parent
