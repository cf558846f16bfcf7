import base64
import struct
import zlib

import numpy as np
import pytest
import trimesh

from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.mesh import box_tets, read_surface_mesh, read_tet_mesh, tet_volumes


@pytest.fixture(scope="module")
def box():
    v, t = box_tets((0.3, 0.2, 0.1), (3, 2, 2))
    v = v + np.array([0.1234567890123, -0.5, 2.0])   # non-trivial digits
    return v, t


def _same(read, ref):
    v, t = read
    assert v.dtype == np.float64 and t.dtype == np.int32
    assert len(t) == len(ref[1])
    np.testing.assert_allclose(v[t], ref[0][ref[1]], rtol=0, atol=1e-12)
    assert np.all(tet_volumes(v, t) > 0)


def _fmt(x):
    return " ".join(repr(float(c)) for c in x)


# Node ids in Gmsh/TetGen files are arbitrary: scatter them and add an unused node.
def _ids(n):
    return 1000 + 7 * np.arange(n)[::-1]


# ------------------------------------------------------------------ writers

def write_msh1(path, v, t):
    ids = _ids(len(v))
    lines = ["$NOD", str(len(v) + 1)]
    lines += [f"{i} {_fmt(x)}" for i, x in zip(ids, v)] + ["5 9 9 9", "$ENDNOD", "$ELM"]
    lines += [str(len(t) + 1), "1 15 1 1 1 " + str(ids[0])]
    lines += [f"{k + 2} 4 1 1 4 " + " ".join(map(str, ids[e])) for k, e in enumerate(t)]
    lines += ["$ENDELM"]
    path.write_text("\n".join(lines) + "\n")


def write_msh2(path, v, t):
    ids = _ids(len(v))
    lines = ["$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$PhysicalNames", "1",
             '3 1 "body"', "$EndPhysicalNames", "$Nodes", str(len(v) + 1)]
    lines += [f"{i} {_fmt(x)}" for i, x in zip(ids, v)] + ["5 9 9 9", "$EndNodes"]
    lines += ["$Elements", str(len(t) + 1), f"1 2 2 0 1 {ids[0]} {ids[1]} {ids[2]}"]
    lines += [f"{k + 2} 4 {2 + k % 2} 1 7" + (" 3" if k % 2 else "") + " "
              + " ".join(map(str, ids[e])) for k, e in enumerate(t)]
    lines += ["$EndElements"]
    path.write_text("\n".join(lines) + "\n")


def write_msh2_binary(path, v, t):
    ids = _ids(len(v))
    out = b"$MeshFormat\n2.2 1 8\n" + struct.pack("<i", 1) + b"\n$EndMeshFormat\n"
    out += b"$Nodes\n%d\n" % len(v)
    rec = np.zeros(len(v), dtype=[("id", "<i4"), ("x", "<f8", 3)])
    rec["id"], rec["x"] = ids, v
    out += rec.tobytes() + b"\n$EndNodes\n$Elements\n%d\n" % (len(t) + 1)
    out += np.array([2, 1, 2, 1, 0, 0, ids[0], ids[1], ids[2]], "<i4").tobytes()
    body = np.column_stack([np.arange(len(t)) + 2, np.zeros(len(t)), np.zeros(len(t)),
                            ids[t]]).astype("<i4")
    out += np.array([4, len(t), 2], "<i4").tobytes() + body.tobytes()
    out += b"\n$EndElements\n"
    path.write_bytes(out)


def write_msh4(path, v, t):
    ids = _ids(len(v))
    n1 = len(v) // 2
    lines = ["$MeshFormat", "4.1 0 8", "$EndMeshFormat", "$Entities", "0 0 0 1",
             "1 0 0 0 1 1 1 0 0", "$EndEntities", "$Nodes",
             f"2 {len(v)} {ids.min()} {ids.max()}"]
    for lo, hi in ((0, n1), (n1, len(v))):
        lines += [f"3 1 0 {hi - lo}"] + [str(i) for i in ids[lo:hi]]
        lines += [_fmt(x) for x in v[lo:hi]]
    lines += ["$EndNodes", "$Elements", f"2 {len(t) + 1} 1 {len(t) + 1}", "2 1 2 1",
              f"1 {ids[0]} {ids[1]} {ids[2]}", f"3 1 4 {len(t)}"]
    lines += [f"{k + 2} " + " ".join(map(str, ids[e])) for k, e in enumerate(t)]
    lines += ["$EndElements"]
    path.write_text("\n".join(lines) + "\n")


def write_msh4_binary(path, v, t):
    ids = _ids(len(v)).astype("<u8")
    u8 = lambda *x: np.array(x, "<u8").tobytes()  # noqa: E731
    i4 = lambda *x: np.array(x, "<i4").tobytes()  # noqa: E731
    out = b"$MeshFormat\n4.1 1 8\n" + i4(1) + b"\n$EndMeshFormat\n"
    out += b"$Nodes\n" + u8(1, len(v), ids.min(), ids.max()) + i4(3, 1, 0) + u8(len(v))
    out += ids.tobytes() + np.ascontiguousarray(v, "<f8").tobytes() + b"\n$EndNodes\n"
    out += b"$Elements\n" + u8(2, len(t) + 1, 1, len(t) + 1)
    out += i4(2, 1, 2) + u8(1) + u8(1, ids[0], ids[1], ids[2])
    body = np.column_stack([np.arange(len(t)) + 2, ids[t]]).astype("<u8")
    out += i4(3, 1, 4) + u8(len(t)) + body.tobytes() + b"\n$EndElements\n"
    path.write_bytes(out)


def write_vtk(path, v, t, new_layout=False):
    lines = ["# vtk DataFile Version 3.0", "box", "ASCII", "DATASET UNSTRUCTURED_GRID",
             f"POINTS {len(v)} double"] + [_fmt(x) for x in v]
    # One extra triangle cell to check that other cells are skipped.
    if new_layout:
        offs = np.concatenate([[0, 3], 3 + 4 * np.arange(1, len(t) + 1)])
        conn = np.concatenate([[0, 1, 2], t.ravel()])
        lines += [f"CELLS {len(offs)} {len(conn)}", "OFFSETS vtktypeint64",
                  " ".join(map(str, offs)), "CONNECTIVITY vtktypeint64",
                  " ".join(map(str, conn))]
    else:
        lines += [f"CELLS {len(t) + 1} {5 * len(t) + 4}", "3 0 1 2"]
        lines += ["4 " + " ".join(map(str, e)) for e in t]
    lines += [f"CELL_TYPES {len(t) + 1}", "5"] + ["10"] * len(t)
    lines += [f"POINT_DATA {len(v)}", "SCALARS s double 1", "LOOKUP_TABLE default"]
    lines += ["0"] * len(v)
    path.write_text("\n".join(lines) + "\n")


def _b64(arr, mode):
    raw = np.ascontiguousarray(arr).tobytes()
    if mode == "joined":
        return base64.b64encode(struct.pack("<I", len(raw)) + raw).decode()
    if mode == "separate":
        return (base64.b64encode(struct.pack("<I", len(raw))).decode()
                + base64.b64encode(raw).decode())
    comp = zlib.compress(raw)
    head = struct.pack("<4I", 1, len(raw), len(raw), len(comp))
    return base64.b64encode(head).decode() + base64.b64encode(comp).decode()


def write_vtu(path, v, t, mode="ascii"):
    arrays = {"points": np.asarray(v, "<f8"), "connectivity": t.astype("<i8").ravel(),
              "offsets": (4 * np.arange(1, len(t) + 1)).astype("<i8"),
              "types": np.full(len(t), 10, "<u1")}
    types = {"points": "Float64", "connectivity": "Int64", "offsets": "Int64",
             "types": "UInt8"}
    appended, offset = [], 0

    def da(name):
        nonlocal offset
        a = arrays[name]
        attrs = f'type="{types[name]}" Name="{name}"' + (
            ' NumberOfComponents="3"' if name == "points" else "")
        if mode == "ascii":
            return f'<DataArray {attrs} format="ascii">\n{" ".join(map(repr, a.ravel().tolist()))}' \
                   f'\n</DataArray>'
        if mode in ("joined", "separate", "zlib"):
            return f'<DataArray {attrs} format="binary">\n  {_b64(a, mode)}\n</DataArray>'
        raw = struct.pack("<I", a.nbytes) + a.tobytes()
        if mode == "appended_b64":
            raw = base64.b64encode(raw)
        appended.append(raw)
        tag = f'<DataArray {attrs} format="appended" offset="{offset}"/>'
        offset += len(raw)
        return tag

    comp = ' compressor="vtkZLibDataCompressor"' if mode == "zlib" else ""
    body = (f'<?xml version="1.0"?>\n<VTKFile type="UnstructuredGrid" version="1.0" '
            f'byte_order="LittleEndian" header_type="UInt32"{comp}>\n<UnstructuredGrid>\n'
            f'<Piece NumberOfPoints="{len(v)}" NumberOfCells="{len(t)}">\n'
            f'<Points>{da("points")}</Points>\n<Cells>{da("connectivity")}{da("offsets")}'
            f'{da("types")}</Cells>\n</Piece>\n</UnstructuredGrid>\n')
    out = body.encode()
    if appended:
        enc = "base64" if mode == "appended_b64" else "raw"
        out += f'<AppendedData encoding="{enc}">\n_'.encode() + b"".join(appended)
        out += b"\n</AppendedData>\n"
    out += b"</VTKFile>\n"
    path.write_bytes(out)


def write_tetgen(stem, v, t, base=1):
    ids = np.arange(len(v)) + base
    node = ["# written by the test", f"{len(v)} 3 1 1"]
    node += [f"{i} {_fmt(x)} 0.5 {i % 2}  # comment" for i, x in zip(ids, v)]
    stem.with_suffix(".node").write_text("\n".join(node) + "\n")
    ele = [f"{len(t)} 4 1"] + [f"{k + base} " + " ".join(map(str, ids[e])) + " 7"
                               for k, e in enumerate(t)]
    stem.with_suffix(".ele").write_text("\n".join(ele) + "\n")


# ------------------------------------------------------------------ reading

def test_liver_msh_v1(models_dir):
    v, t = read_tet_mesh(models_dir / "liver_sofa_tet596.msh")
    assert t.shape == (596, 4) and len(v) <= 181
    assert v.dtype == np.float64 and t.dtype == np.int32
    vol = tet_volumes(v, t)
    assert np.all(vol > 0)
    assert vol.sum() == pytest.approx(36.56, abs=1e-2)


WRITERS = {
    "v1.msh": write_msh1, "v2.msh": write_msh2, "v2bin.msh": write_msh2_binary,
    "v4.msh": write_msh4, "v4bin.msh": write_msh4_binary, "a.vtk": write_vtk,
    "b.vtk": lambda p, v, t: write_vtk(p, v, t, new_layout=True),
    **{f"{m}.vtu": (lambda m: lambda p, v, t: write_vtu(p, v, t, m))(m)
       for m in ("ascii", "joined", "separate", "zlib", "appended_raw", "appended_b64")},
}


@pytest.mark.parametrize("name", sorted(WRITERS))
def test_round_trip(tmp_path, box, name):
    path = tmp_path / name
    WRITERS[name](path, *box)
    _same(read_tet_mesh(path), box)


@pytest.mark.parametrize("base", [0, 1])
@pytest.mark.parametrize("which", [".node", ".ele"])
def test_tetgen(tmp_path, box, base, which):
    write_tetgen(tmp_path / "m", *box, base=base)
    _same(read_tet_mesh(tmp_path / f"m{which}"), box)


def test_tetgen_negative_orientation_flipped(tmp_path, box):
    v, t = box
    write_tetgen(tmp_path / "m", v, t[:, [0, 2, 1, 3]])
    rv, rt = read_tet_mesh(tmp_path / "m.ele")
    assert np.all(tet_volumes(rv, rt) > 0)
    assert tet_volumes(rv, rt).sum() == pytest.approx(0.3 * 0.2 * 0.1)


def test_unused_vertices_dropped(tmp_path):
    v, t = box_tets((1, 1, 1), (2, 2, 2))
    keep = t[:6]                                 # one cube out of eight
    write_vtk(tmp_path / "m.vtk", v, keep)
    rv, rt = read_tet_mesh(tmp_path / "m.vtk")
    assert len(rv) == 8 and rt.max() == 7


# ------------------------------------------------------------------ errors

def _err(path, *patterns):
    with pytest.raises(InputError) as e:
        read_tet_mesh(path)
    msg = str(e.value)
    assert str(path) in msg
    for p in patterns:
        assert p in msg, msg
    return msg


def test_mixed_orientation(tmp_path, box):
    v, t = box
    t = t.copy()
    t[4] = t[4, [1, 0, 2, 3]]
    write_msh2(tmp_path / "m.msh", v, t)
    _err(tmp_path / "m.msh", "inverted", "1 of 72", "first: tet 4")


def test_missing_and_unknown(tmp_path):
    _err(tmp_path / "nope.msh", "no such file")
    (tmp_path / "m.xyz").write_text("1 2 3\n")
    _err(tmp_path / "m.xyz", "extension")
    (tmp_path / "empty.msh").write_text("")
    _err(tmp_path / "empty.msh", "not a Gmsh mesh")


@pytest.mark.parametrize("name", ["v1.msh", "v2.msh", "v4.msh", "v2bin.msh", "v4bin.msh",
                                  "a.vtk", "b.vtk", "ascii.vtu", "joined.vtu", "zlib.vtu",
                                  "appended_raw.vtu"])
def test_truncated(tmp_path, box, name):
    path = tmp_path / name
    WRITERS[name](path, *box)
    data = path.read_bytes()
    for frac in (0.3, 0.6, 0.9):
        path.write_bytes(data[:int(len(data) * frac)])
        _err(path)


def test_malformed_messages(tmp_path, box):
    v, t = box
    p = tmp_path / "m.msh"
    write_msh2(p, v, t)
    text = p.read_text()
    lines = text.split("\n")
    i = lines.index("$Nodes") + 3
    bad = lines.copy()
    bad[i] = bad[i].replace(bad[i].split()[1], "abc")
    p.write_text("\n".join(bad))
    _err(p, "$Nodes", f"line {i + 1}", "not a number", "'abc'")
    p.write_text(text.replace("$EndElements", ""))
    _err(p, "$Elements", "not closed")
    j = lines.index("$Elements") + 3
    bad = lines.copy()
    bad[j] = " ".join(bad[j].split()[:-1])
    p.write_text("\n".join(bad))
    _err(p, "$Elements", f"line {j + 1}")
    bad = lines.copy()
    bad[j] = bad[j].rsplit(" ", 1)[0] + " 999999"
    p.write_text("\n".join(bad))
    _err(p, "undefined nodes", "999999")
    p.write_text(text.replace("2.2 0 8", "3.0 0 8"))
    _err(p, "version 3.0")


def test_vtu_malformed(tmp_path, box):
    p = tmp_path / "m.vtu"
    write_vtu(p, *box, mode="joined")
    text = p.read_text()
    p.write_text(text.replace("</Points>", ""))
    _err(p, "XML error", "line")
    start = text.index('format="binary">') + len('format="binary">') + 10
    p.write_text(text[:start] + "!!!!" + text[start + 4:])
    _err(p, "Points")
    p.write_text(text.replace('type="UnstructuredGrid"', 'type="PolyData"'))
    _err(p, "UnstructuredGrid")


def test_vtk_binary_unsupported(tmp_path, box):
    p = tmp_path / "m.vtk"
    write_vtk(p, *box)
    p.write_text(p.read_text().replace("ASCII", "BINARY", 1))
    _err(p, "binary legacy VTK is not supported")


def test_tetgen_missing_sibling(tmp_path, box):
    write_tetgen(tmp_path / "m", *box)
    (tmp_path / "m.ele").unlink()
    _err(tmp_path / "m.node", "m.ele is missing")


# ------------------------------------------------------------------ surfaces

def test_surface_ok(tmp_path):
    m = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    for ext in ("obj", "stl", "ply", "off"):
        p = tmp_path / f"b.{ext}"
        m.export(p)
        v, f = read_surface_mesh(p)
        assert v.dtype == np.float64 and f.dtype == np.int32
        assert trimesh.Trimesh(v, f).volume == pytest.approx(6.0)


def test_surface_errors(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        read_surface_mesh(tmp_path / "missing.obj")
    m = trimesh.creation.box()
    holed = trimesh.Trimesh(m.vertices, m.faces[2:], process=False)
    holed.export(tmp_path / "h.obj")
    with pytest.raises(InputError, match=r"not watertight: 4 boundary edges.*must be closed"):
        read_surface_mesh(tmp_path / "h.obj")
    inv = trimesh.Trimesh(m.vertices, m.faces[:, ::-1], process=False)
    inv.export(tmp_path / "i.obj")
    with pytest.raises(InputError, match="not a volume"):
        read_surface_mesh(tmp_path / "i.obj")
    (tmp_path / "e.obj").write_text("# nothing\n")
    with pytest.raises(InputError, match="empty"):
        read_surface_mesh(tmp_path / "e.obj")


def test_surface_text_not_utf8_and_stray_bytes(tmp_path):
    """A Latin-1 comment, an ASCII STL named in Latin-1, a binary STL with stray bytes: all read as the clean file."""
    m = trimesh.creation.box(extents=(1.0, 2.0, 3.0))
    m.export(tmp_path / "b.obj")
    ref = read_surface_mesh(tmp_path / "b.obj")
    (tmp_path / "c.obj").write_bytes(b"# caf\xe9 (Latin-1)\n" + (tmp_path / "b.obj").read_bytes())
    v, f = read_surface_mesh(tmp_path / "c.obj")
    np.testing.assert_array_equal(v, ref[0])
    np.testing.assert_array_equal(f, ref[1])
    ascii_stl = trimesh.exchange.stl.export_stl_ascii(m).replace("solid", "solid caf\xe9", 1)
    (tmp_path / "a.stl").write_bytes(ascii_stl.encode("latin-1"))
    binary = trimesh.exchange.stl.export_stl(m)
    (tmp_path / "p.stl").write_bytes(binary + b"\0\0\0\0\n")
    for name in ("a.stl", "p.stl"):
        v, f = read_surface_mesh(tmp_path / name)
        assert trimesh.Trimesh(v, f).volume == pytest.approx(6.0), name


def test_surface_corrupt_files_are_named(tmp_path):
    m = trimesh.creation.box()
    binary = trimesh.exchange.stl.export_stl(m)
    (tmp_path / "t.stl").write_bytes(binary[:200])
    with pytest.raises(InputError, match=r"cut short: .* 12 triangles \(684 bytes\), the file has 200 "):
        read_surface_mesh(tmp_path / "t.stl")
    lines = trimesh.exchange.obj.export_obj(m).splitlines()
    at = next(i for i, line in enumerate(lines) if line.startswith("v "))
    nan = lines[:at] + ["v nan 0 0"] + lines[at + 1:]
    (tmp_path / "n.obj").write_text("\n".join(nan) + "\n")
    with pytest.raises(InputError, match="NaN or infinite"):
        read_surface_mesh(tmp_path / "n.obj")
    (tmp_path / "i.obj").write_text("\n".join(lines + ["f 1 2 99999"]) + "\n")
    with pytest.raises(InputError, match="a face refers to a vertex that does not exist"):
        read_surface_mesh(tmp_path / "i.obj")
