"""Genus of the closed CAD parts of ../shared/data/misc/cad (until now only the bench computed it).

Reference: the Euler characteristic of the vertex-merged mesh from trimesh (independent of our fan
and edge bookkeeping), genus = (2 * components - chi) / 2 for closed orientable surfaces; plus the
genus a person can count on the named parts.
"""
import pytest
import trimesh

from gem3d_bench.geometry.io import load_mesh
from gem3d_bench.geometry.topology import mesh_topology

COUNTED = {"3holes.off": 3, "fertility.off": 4, "torus.STL": 1, "fandisk.obj": 0, "round.stl": 1,
           "plate_holes.STL": 5, "angle_block.STL": 1}


def test_cad_genus_matches_euler_characteristic(shared_data):
    files = sorted((shared_data / "misc" / "cad").iterdir())
    if not files:
        pytest.skip(f"no CAD parts in {shared_data / 'misc' / 'cad'}")
    seen = {}
    for p in files:
        m = load_mesh(p)
        t = mesh_topology(m)
        ref = trimesh.Trimesh(m.vertices, m.faces, process=True)  # merges duplicate vertices
        assert ref.is_watertight, p.name
        comps = len(ref.split(only_watertight=False))
        assert t["is_watertight"] and t["num_components"] == comps, p.name
        assert t["genus"] == (2 * comps - ref.euler_number) // 2, (p.name, t["genus"], ref.euler_number)
        seen[p.name] = t["genus"]
    for name, g in COUNTED.items():
        if name in seen:
            assert seen[name] == g, name
    assert set(COUNTED) <= set(seen), f"expected CAD parts missing: {sorted(set(COUNTED) - set(seen))}"
