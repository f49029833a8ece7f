"""glTF 2.0 scene loader (geometry/gltf): every shared file against counts and extents written from its
accessors, built files for each rule (modes, winding, quantisation, sparse, extensions), meshopt codecs."""
from __future__ import annotations

import base64
import json
import struct
import sys

import numpy as np
import pytest

from gem3d_bench.geometry.gltf import GltfError, load_gltf
from gem3d_bench.geometry.gltf import meshopt
from gem3d_bench.geometry.io import MeshLoadError, load_mesh

R = 0.9303051233291626  # DenseSphere's node scale

# file → (faces, min xyz, max xyz, extra checks), from the accessors' counts / min / max and the node
# transforms (face count = index count / 3, or vertex count / 3 without indices, summed over placements)
EXPECTED = {
    # gltfpack: uint16 positions 0..16383 (KHR_mesh_quantization, not normalised), node scale 6.10388815e-05,
    # translation -0.5 → the unit box
    "gltf-transform/BoxMeshopt.glb": (12, [-0.5] * 3, [0.5] * 3),
    # Draco, int16 normalised positions ±32555/32767/32575 (÷ 32767), node scale R
    "gltf-transform/DenseSphere.glb": (92160 // 3, [-R * 32555 / 32767, -R, -R * 32575 / 32767],
                                       [R * 32555 / 32767, R, R * 32575 / 32767]),
    # 6 meshes in 7 nodes (mesh 5 twice, at x = ±6, its x extent ±1.25): (2880+240+372+36+186+2·3456)/3
    "gltf-transform/ShapeCollection.glb": (3542, [-7.25, -1, -1.25], [7.25, 1, 1.25]),
    # a ±0.01 cube scaled by 100 (morph targets not applied)
    "khronos/AnimatedMorphCube/AnimatedMorphCube.gltf": (12, [-1] * 3, [1] * 3),
    "khronos/BoxInterleaved.glb": (12, [-0.5] * 3, [0.5] * 3),
    "khronos/BoxTextured.glb": (12, [-0.5] * 3, [0.5] * 3),
    "khronos/Box_Draco.glb": (12, [-0.5] * 3, [0.5] * 3),
    # skinned: joint world matrices × inverse bind matrices = the root's Z-up → Y-up matrix, so
    # (x, y, z) of the accessor's min/max → (x, z, -y)
    "khronos/CesiumMan.glb": (14016 // 3, [-0.131, 0.0, -0.5691369], [0.180954, 1.50655, 0.5691371]),
    # body (5232+168+864)/3 = 2088 faces + the wheel mesh (2304/3) in two nodes
    "khronos/CesiumMilkTruck.glb": (2088 + 2 * 768, [-2.430910, None, -1.396], [2.438, 2.58437, 1.396]),
    # skinned, joints stored at bind: the POSITION accessor's min / max, 1728 vertices without indices
    "khronos/Fox/Fox.gltf": (576, [-12.592718, -0.121745, -88.095001], [12.592718, 78.907188, 66.624863]),
    # triangles 18/3 + strip (6 indices) 4 + fan (8 indices) 6, at (-2, -3), (0, -3), (2, -3); a ±0.866 x ±1 hexagon
    "khronos/MeshPrimitiveModes/MeshPrimitiveModes.gltf": (16, [-2.866, -4, 0], [2.866, -2, 0]),
    # 125 instances of a 12-triangle unit cube (extents: checked per instance below)
    "khronos/SimpleInstancing/SimpleInstancing.gltf": (125 * 12, None, None),
    # the sparse accessor lifts 3 vertices to y = 4 (accessor max [6, 4, 0])
    "khronos/SimpleSparseAccessor/SimpleSparseAccessor.gltf": (12, [0, 0, 0], [6, 4, 0]),
    "khronos/TriangleWithoutIndices/TriangleWithoutIndices.gltf": (1, [0, 0, 0], [1, 1, 0]),
    # Sketchfab exports: the index accessors' counts summed over the mesh nodes; extents after the Z-up root
    "objaverse-v1/0290737f64b14b08b87faa644580f3a9.glb": (1848, [-4.9705, -4.055, -3.86594], [4.9705, 4.055, 3.86594]),
    "objaverse-v1/9bc465a181f349908b95d030f541663a.glb": (1486, None, None),
    "objaverse-v1/b416732d162e4e4d92ee9a37c65fedbc.glb": (13900, None, None),
    # positions 0..(85, 130, 65), translated by (-5, 0, -60) and then (0, -92.5001068, -37.5000114)
    "objaverse-v1/db7339a98f464ff38e3c3e32c924ca65.glb": (14402, [-5, -92.50010681, -97.50001144],
                                                          [80, 37.49989319, -32.50001144]),
    "objaverse-v1/e2ec7e244a1b4e328c92f57b4709257e.glb": (104, None, None),
}
NEEDS_DRACO = {"gltf-transform/DenseSphere.glb", "khronos/Box_Draco.glb"}


def _draco() -> bool:
    from gem3d_bench.geometry.gltf import draco_available

    return draco_available()


@pytest.fixture(scope="module")
def gltf_dir(shared_data):
    d = shared_data / "gltf"
    if not d.is_dir():
        pytest.skip(f"no {d}")
    return d


@pytest.mark.shared
def test_every_shared_file_has_an_expectation(gltf_dir):
    found = sorted(p.relative_to(gltf_dir).as_posix() for p in gltf_dir.rglob("*") if p.suffix in (".glb", ".gltf"))
    assert found == sorted(EXPECTED)


@pytest.mark.shared
@pytest.mark.parametrize("name", sorted(EXPECTED))
def test_shared_file_loads_as_its_accessors_say(gltf_dir, name):
    if name in NEEDS_DRACO and not _draco():
        with pytest.raises(GltfError, match="KHR_draco_mesh_compression"):
            load_gltf(gltf_dir / name)
        return
    faces, lo, hi = EXPECTED[name]
    s = load_gltf(gltf_dir / name)
    assert s.faces.shape == (faces, 3) and s.faces.dtype == np.int64
    assert s.faces.min() >= 0 and s.faces.max() < len(s.vertices)
    for want, got in ((lo, s.vertices.min(axis=0)), (hi, s.vertices.max(axis=0))):
        if want is not None:
            for w, g in zip(want, got):
                if w is not None:
                    assert g == pytest.approx(w, abs=2e-5), (name, got)
    mesh = load_mesh(gltf_dir / name)  # the pipeline's loader takes the same path
    assert len(mesh.faces) == faces and mesh.area > 0


@pytest.mark.shared
def test_trimesh_agrees_where_it_reads_the_file(gltf_dir):
    """trimesh flattens plain scenes (node transforms, shared meshes) right: the same faces and bounds."""
    import warnings

    import trimesh

    for name in ("gltf-transform/ShapeCollection.glb", "khronos/CesiumMilkTruck.glb",
                 "objaverse-v1/9bc465a181f349908b95d030f541663a.glb",
                 "objaverse-v1/b416732d162e4e4d92ee9a37c65fedbc.glb",
                 "objaverse-v1/e2ec7e244a1b4e328c92f57b4709257e.glb"):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            ref = trimesh.util.concatenate(list(trimesh.load(gltf_dir / name, force="scene", process=False).dump()))
        s = load_gltf(gltf_dir / name)
        assert len(s.faces) == len(ref.faces)
        np.testing.assert_allclose([s.vertices.min(0), s.vertices.max(0)], ref.bounds, atol=1e-5)
        assert s.faces.shape[0] == EXPECTED[name][0]


@pytest.mark.shared
def test_scene_counts_and_licence_extras(gltf_dir):
    s = load_gltf(gltf_dir / "objaverse-v1/0290737f64b14b08b87faa644580f3a9.glb")
    assert (s.num_nodes, s.num_meshes, s.num_placements) == (14, 7, 7)
    assert s.extras["license"].startswith("CC-BY-4.0") and s.extras["title"] == "Passarela"
    t = load_gltf(gltf_dir / "gltf-transform/ShapeCollection.glb")
    assert (t.num_nodes, t.num_meshes, t.num_placements) == (7, 6, 7)  # one mesh in two nodes


@pytest.mark.shared
def test_mesh_primitive_modes_drop_and_count_points_and_lines(gltf_dir):
    s = load_gltf(gltf_dir / "khronos/MeshPrimitiveModes/MeshPrimitiveModes.gltf")
    assert s.dropped_by_mode == {"line_loop": 1, "line_strip": 1, "lines": 1, "points": 1}
    assert s.dropped_primitives == 4
    m = load_mesh(gltf_dir / "khronos/MeshPrimitiveModes/MeshPrimitiveModes.gltf")
    assert m.metadata["num_dropped_primitives"] == 4


@pytest.mark.shared
def test_instancing_matches_a_per_instance_reference(gltf_dir):
    """Each of the 125 cubes = T·R·S of its instance (scipy's quaternion convention) applied to the cube."""
    from scipy.spatial.transform import Rotation

    from gem3d_bench.geometry.gltf.container import Document

    path = gltf_dir / "khronos/SimpleInstancing/SimpleInstancing.gltf"
    doc = Document.open(path)
    cube = doc.accessor(1)
    t, q, sc = doc.accessor(3), doc.accessor(4), doc.accessor(5)
    s = load_gltf(path)
    assert s.num_placements == 125
    v = s.vertices.reshape(125, 24, 3)
    for k in range(125):
        want = Rotation.from_quat(q[k]).apply(cube * sc[k]) + t[k]
        np.testing.assert_allclose(v[k], want, atol=1e-9)
    np.testing.assert_allclose(v[0], cube)  # instance 0: identity


@pytest.mark.shared
def test_draco_missing_is_a_named_failure_never_zeros(gltf_dir, monkeypatch):
    monkeypatch.setitem(sys.modules, "DracoPy", None)  # import DracoPy → ImportError
    with pytest.raises(GltfError, match="KHR_draco_mesh_compression.*not installed"):
        load_gltf(gltf_dir / "khronos/Box_Draco.glb")
    with pytest.raises(MeshLoadError, match="KHR_draco_mesh_compression"):
        load_mesh(gltf_dir / "gltf-transform/DenseSphere.glb")


@pytest.mark.shared
def test_box_meshopt_decodes_to_the_box(gltf_dir):
    s = load_gltf(gltf_dir / "gltf-transform/BoxMeshopt.glb")
    tri = s.vertices[s.faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    np.testing.assert_allclose(area, 0.5, atol=1e-6)  # 12 half-faces of the unit box
    assert len(np.unique(np.round(s.vertices, 6), axis=0)) == 8


# ---- built files: one rule each ---------------------------------------------------------------------

def gltf_file(tmp_path, positions, indices=None, *, mode=4, nodes=None, pos_ctype=5126, normalized=False,
              extra_doc=None, sparse=None, name="t.gltf"):
    """Write a one-mesh .gltf with its buffer as a data: URI; positions already in the stored dtype."""
    pos = np.asarray(positions)
    blobs, views, accessors = [], [], []

    def add(arr, ctype, typ, count, **kw):
        off = sum(len(b) for b in blobs)
        b = arr.tobytes()
        b += b"\0" * (-len(b) % 4)
        blobs.append(b)
        views.append({"buffer": 0, "byteOffset": off, "byteLength": len(arr.tobytes())})
        accessors.append({"bufferView": len(views) - 1, "componentType": ctype, "count": count, "type": typ, **kw})
        return len(accessors) - 1

    pa = add(pos, pos_ctype, "VEC3", len(pos), **({"normalized": True} if normalized else {}))
    prim = {"attributes": {"POSITION": pa}, "mode": mode}
    if indices is not None:
        idx = np.asarray(indices, np.uint32)
        prim["indices"] = add(idx, 5125, "SCALAR", len(idx))
    if sparse is not None:
        ids, vals = sparse
        i_off = sum(len(b) for b in blobs)
        ib = np.asarray(ids, np.uint16).tobytes()
        blobs.append(ib + b"\0" * (-len(ib) % 4))
        views.append({"buffer": 0, "byteOffset": i_off, "byteLength": len(ib)})
        v_off = sum(len(b) for b in blobs)
        vb = np.asarray(vals, np.float32).tobytes()
        blobs.append(vb)
        views.append({"buffer": 0, "byteOffset": v_off, "byteLength": len(vb)})
        accessors.append({"componentType": 5126, "count": len(pos), "type": "VEC3",  # no bufferView: zeros
                          "sparse": {"count": len(ids),
                                     "indices": {"bufferView": len(views) - 2, "componentType": 5123},
                                     "values": {"bufferView": len(views) - 1}}})
        prim["attributes"]["POSITION"] = len(accessors) - 1
    data = b"".join(blobs)
    doc = {"asset": {"version": "2.0"}, "scene": 0, "scenes": [{"nodes": [0]}],
           "nodes": nodes or [{"mesh": 0}], "meshes": [{"primitives": [prim]}], "accessors": accessors,
           "bufferViews": views,
           "buffers": [{"byteLength": len(data),
                        "uri": "data:application/octet-stream;base64," + base64.b64encode(data).decode()}]}
    doc.update(extra_doc or {})
    p = tmp_path / name
    p.write_text(json.dumps(doc))
    return p


SQUARE = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [2, 0, 0]], np.float32)


def test_triangle_strip_and_fan_winding(tmp_path):
    # strip 0,1,2,3 (spec: p_i = v_i, v_{i+1+i%2}, v_{i+2-i%2}): (0,1,2), then (1,3,2), the same winding
    s = load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2, 3], mode=5))
    assert s.faces.tolist() == [[0, 1, 2], [1, 3, 2]]
    # fan 0,1,2,3: (1,2,0), (2,3,0)
    f = load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2, 3], mode=6, name="f.gltf"))
    assert f.faces.tolist() == [[1, 2, 0], [2, 3, 0]]


def test_negative_determinant_flips_winding_and_nodes_compose(tmp_path):
    nodes = [{"children": [1], "translation": [10, 0, 0]}, {"mesh": 0, "scale": [-1, 1, 1]}]
    s = load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2], nodes=nodes))
    assert s.faces.tolist() == [[0, 2, 1]]
    np.testing.assert_allclose(s.vertices[:3], [[10, 0, 0], [9, 0, 0], [9, 1, 0]])


def test_shared_mesh_is_placed_per_node(tmp_path):
    nodes = [{"children": [1, 2]}, {"mesh": 0}, {"mesh": 0, "translation": [0, 0, 5]}]
    s = load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2], nodes=nodes))
    assert len(s.faces) == 2 and s.num_meshes == 1 and s.num_placements == 2 and s.num_nodes == 3
    assert s.vertices[:, 2].max() == 5


@pytest.mark.parametrize("ctype,dtype,scale", [(5120, np.int8, 127), (5121, np.uint8, 255),
                                               (5122, np.int16, 32767), (5123, np.uint16, 65535)])
def test_normalized_integer_positions_are_rescaled(tmp_path, ctype, dtype, scale):
    raw = np.array([[0, 0, 0], [scale, 0, 0], [0, scale, 0]], dtype)
    s = load_gltf(gltf_file(tmp_path, raw, [0, 1, 2], pos_ctype=ctype, normalized=True))
    np.testing.assert_allclose(s.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0]])


def test_integer_positions_are_values_scaled_by_the_node(tmp_path):
    raw = np.array([[0, 0, 0], [100, 0, 0], [0, 100, 0]], np.uint16)
    s = load_gltf(gltf_file(tmp_path, raw, [0, 1, 2], pos_ctype=5123, nodes=[{"mesh": 0, "scale": [0.01] * 3}]))
    np.testing.assert_allclose(s.vertices.max(axis=0), [1, 1, 0])


def test_sparse_accessor_without_buffer_view(tmp_path):
    s = load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2], sparse=([1, 2], [[3, 0, 0], [0, 4, 0]])))
    np.testing.assert_allclose(s.vertices[:3], [[0, 0, 0], [3, 0, 0], [0, 4, 0]])


def test_unknown_required_extension_is_named(tmp_path):
    p = gltf_file(tmp_path, SQUARE, [0, 1, 2], extra_doc={"extensionsRequired": ["KHR_materials_unlit",
                                                                                 "EXT_future_geometry"]})
    with pytest.raises(GltfError, match="requires extension EXT_future_geometry"):
        load_gltf(p)


def test_bad_files_give_named_reasons(tmp_path):
    with pytest.raises(GltfError, match="index 7 out of range for 5 vertices"):
        load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 7]))
    with pytest.raises(GltfError, match="its own ancestor"):
        load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2], nodes=[{"children": [1]}, {"children": [0], "mesh": 0}],
                            name="c.gltf"))
    with pytest.raises(GltfError, match="over 1 faces"):
        load_gltf(gltf_file(tmp_path, SQUARE, [0, 1, 2, 0, 2, 3], name="m.gltf"), max_faces=1)
    with pytest.raises(MeshLoadError, match="only lines primitives"):
        load_mesh(gltf_file(tmp_path, SQUARE, [0, 1, 1, 2], mode=1, name="l.gltf"))
    trunc = tmp_path / "t.glb"
    trunc.write_bytes(b"glTF" + struct.pack("<II", 2, 4000) + b"\0" * 20)
    with pytest.raises(MeshLoadError, match="GLB truncated: header says 4000 bytes, file has 32"):
        load_mesh(trunc)
    bad = tmp_path / "b.gltf"
    bad.write_text('{"asset": {"version": "1.0"}}')
    with pytest.raises(MeshLoadError, match="only glTF 2.0"):
        load_mesh(bad)


# ---- meshopt codecs ---------------------------------------------------------------------------------

def _zigzag8(d: int) -> int:
    d &= 0xFF
    return ((d << 1) & 0xFF) ^ (0xFF if d & 0x80 else 0)


def encode_vertex_buffer(data: bytes, count: int, stride: int, rng) -> bytes:
    """A test encoder of mode ATTRIBUTES (version 0), picking each group's header at random among those
    that can hold its deltas, so every header and the sentinel path get used."""
    out = bytearray([0xA0])
    last = bytearray(data[:stride])  # baseline: the first element
    max_block = min((8192 // stride) & ~15, 256)
    for start in range(0, count, max_block):
        n = min(count - start, max_block)
        groups = (n + 15) // 16
        for k in range(stride):
            codes = []
            prev = last[k]
            for i in range(groups * 16):
                v = data[(start + i) * stride + k] if i < n else prev
                codes.append(_zigzag8(v - prev))
                prev = v
            last[k] = data[(start + n - 1) * stride + k]
            hdr = bytearray((groups + 3) // 4)
            body = bytearray()
            for g in range(groups):
                c = codes[16 * g:16 * g + 16]
                bits = 0 if not any(c) else int(rng.integers(1, 4))
                hdr[g // 4] |= bits << (2 * (g % 4))
                if bits == 3:
                    body += bytes(c)
                elif bits in (1, 2):
                    width = 2 if bits == 1 else 4
                    sent = (1 << width) - 1
                    packed = bytearray(16 * width // 8)
                    extra = bytearray()
                    for i, v in enumerate(c):
                        code = v if v < sent else sent
                        if code == sent:
                            extra.append(v)
                        per = 8 // width
                        packed[i // per] |= code << (8 - width * (i % per + 1))
                    body += packed + extra
            out += hdr + body
    tail = max(stride, 32)
    out += bytes(tail - stride) + data[:stride]
    return bytes(out)


@pytest.mark.parametrize("count,stride", [(1, 4), (37, 12), (700, 8), (300, 64)])
def test_meshopt_attributes_round_trip(count, stride):
    rng = np.random.default_rng(count * 1000 + stride)
    walk = np.cumsum(rng.integers(-3, 4, size=(count, stride)), axis=0)  # small deltas and some large ones
    walk[rng.random(walk.shape) < 0.05] += 97
    data = (walk & 0xFF).astype(np.uint8).tobytes()
    enc = encode_vertex_buffer(data, count, stride, rng)
    assert meshopt.decode_vertex_buffer(enc, count, stride) == data


def test_meshopt_attributes_reject_bad_streams():
    with pytest.raises(ValueError, match="expected 0xa0"):
        meshopt.decode_vertex_buffer(b"\xa1" + bytes(40), 1, 4)
    with pytest.raises(GltfError, match="EXT_meshopt_compression stream does not decode"):
        meshopt.decode_buffer_view(b"\xa0" + bytes(3), count=4, stride=4, mode="ATTRIBUTES", filter_=None, where="v")


def test_meshopt_triangles_hand_decoded():
    # 0xf0 with codeaux[0] = 0x00: (next, next, next) = (0, 1, 2); then 0x00: the newest edge (0, 2) and next = 3
    stream = bytes([0xE1, 0xF0, 0x00]) + bytes(16)
    assert meshopt.decode_triangles(stream, 6) == [0, 1, 2, 0, 2, 3]
    # 0xff with 0xff: three explicit indices, zigzag deltas from last: +5 → 5, -2 → 3, +4 → 7
    stream = bytes([0xE1, 0xFF, 0xFF, 10, 3, 8]) + bytes(16)
    assert meshopt.decode_triangles(stream, 3) == [5, 3, 7]
    # then 0x1d: edge 1 of the FIFO ((c, b) = (7, 3)), c = last - 1 = 6
    stream = bytes([0xE1, 0xFF, 0x1D, 0xFF, 10, 3, 8]) + bytes(16)
    assert meshopt.decode_triangles(stream, 6) == [5, 3, 7, 7, 3, 6]
    with pytest.raises(ValueError, match="unread byte"):
        meshopt.decode_triangles(bytes([0xE1, 0xF0, 0x99]) + bytes(16), 3)


def test_meshopt_index_sequence_and_filters():
    # deltas +3 (baseline 0), +10 (baseline 1), -1 (baseline 0): values 3, 10, 2
    enc = bytes([0xD1, 3 << 2, (10 << 2) | 1, (0 << 2) | 2]) + bytes(4)
    assert meshopt.decode_index_sequence(enc, 3) == [3, 10, 2]
    exp = np.array([(-2 & 0xFF) << 24 | 6], np.uint32).tobytes()  # 2^-2 · 6
    assert np.frombuffer(meshopt.apply_filter(exp, 1, 4, "EXPONENTIAL"), "<f4").tolist() == [1.5]
    octa = np.array([0, 0, 127, 9], np.int8).tobytes()
    assert np.frombuffer(meshopt.apply_filter(octa, 1, 4, "OCTAHEDRAL"), np.int8).tolist() == [0, 0, 127, 9]
    quat = np.array([0, 0, 0, (32767 & ~3) | 3], "<i2").tobytes()  # max component 3 (w), the rest 0
    assert np.frombuffer(meshopt.apply_filter(quat, 1, 8, "QUATERNION"), "<i2").tolist() == [0, 0, 0, 32767]


@pytest.mark.shared
def test_damaged_copies_fail_with_a_reason_never_a_crash(gltf_dir, tmp_path):
    """Truncated and byte-flipped copies of every shared file: a MeshLoadError (one shape's failure row) or a
    mesh, never another exception."""
    rng = np.random.default_rng(25)
    for f in sorted(p for p in gltf_dir.rglob("*") if p.suffix in (".glb", ".gltf")):
        data = f.read_bytes()
        for trial in range(6):
            b = bytearray(data)
            if trial % 2 == 0:
                b = b[:int(rng.integers(1, len(b)))]
            else:
                for _ in range(5):
                    b[int(rng.integers(0, min(len(b), 2000 if trial == 1 else len(b))))] = int(rng.integers(0, 256))
            p = tmp_path / f.name
            p.write_bytes(bytes(b))
            try:
                load_mesh(p)
            except MeshLoadError as e:
                assert str(e)
