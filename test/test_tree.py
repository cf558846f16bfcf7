"""The tetrahedra tree: conformity, volumes, midpoints, links, and the tree file's validation."""

import json
import os
import stat
import zipfile

import numpy as np
import pytest

from tet_adaptive_ros.build import build_tree
from tet_adaptive_ros.errors import TreeFileError
from tet_adaptive_ros.scene import BoxBody, default_box_scene
from tet_adaptive_ros.tree import CHILD_LOCAL, load_tree, quality_report, save_tree, subdivide

FACES = np.array([[1, 2, 3], [0, 3, 2], [0, 1, 3], [0, 2, 1]])


@pytest.fixture(scope="module")
def tree():
    cfg = default_box_scene().with_overrides(
        body=BoxBody(size=(0.2, 0.1, 0.05), cells=(2, 2, 1), origin=(0.1, -0.05, 0.0)), levels=2)
    t, _ = build_tree(cfg, progress=False)
    return t


@pytest.fixture(scope="module")
def tree_file(tree, tmp_path_factory):
    path = tmp_path_factory.mktemp("tree") / "box.tree.npz"
    save_tree(tree, path)
    return path


def _volumes(pos, tets):
    x = pos[tets]
    return np.einsum("ij,ij->i", x[:, 1] - x[:, 0], np.cross(x[:, 2] - x[:, 0], x[:, 3] - x[:, 0])) / 6.0


def test_each_level_conforming(tree):
    lo, hi = tree.rest_positions.min(0), tree.rest_positions.max(0)
    for lev in range(tree.n_levels):
        tets = tree.level_tets(lev)
        faces = np.sort(tets[:, FACES].reshape(-1, 3), axis=1)
        uniq, counts = np.unique(faces, axis=0, return_counts=True)
        assert counts.max() == 2, f"level {lev}: a face shared by more than two tets"
        # faces used once are exactly the faces on the box's boundary planes
        centre = tree.rest_positions[uniq].mean(axis=1)
        on_boundary = np.any(np.isclose(centre, lo) | np.isclose(centre, hi), axis=1)
        assert np.array_equal(counts == 1, on_boundary), f"level {lev}: hanging or missing faces"


def test_volumes_sum_to_base(tree):
    vols = _volumes(tree.rest_positions, tree.tets)
    assert np.all(vols > 0)
    base = vols[tree.level_range(0)].sum()
    assert base == pytest.approx(0.2 * 0.1 * 0.05, rel=1e-12)
    for lev in range(1, tree.n_levels):
        assert vols[tree.level_range(lev)].sum() == pytest.approx(base, rel=1e-12)


def test_vertices_are_midpoints_of_parent_edges(tree):
    lev = tree.vertex_level
    base = lev == 0
    assert np.all(tree.vertex_parent_edge[base] == -1)
    a, b = tree.vertex_parent_edge[~base].T
    assert np.all(a >= 0) and np.all(b >= 0)
    mid = 0.5 * (tree.rest_positions[a] + tree.rest_positions[b])
    np.testing.assert_allclose(tree.rest_positions[~base], mid, rtol=0, atol=1e-15)
    assert np.all(lev[a] < lev[~base]) and np.all(lev[b] < lev[~base])
    assert np.all(np.diff(lev) >= 0), "vertices must be ordered by level"


def test_parent_child_links(tree):
    offs = tree.level_offsets
    L = tree.n_levels
    vols = _volumes(tree.rest_positions, tree.tets)
    for lev in range(L):
        ids = np.arange(offs[lev], offs[lev + 1])
        assert np.all(tree.tet_level[ids] == lev)
        if lev == 0:
            assert np.all(tree.tet_parent[ids] == -1)
        if lev == L - 1:
            assert np.all(tree.tet_children[ids] == -1)
            assert np.all(tree.tet_fine_vertices[ids] == -1)
            continue
        kids = tree.tet_children[ids]
        assert np.all((kids >= offs[lev + 1]) & (kids < offs[lev + 2]))
        assert np.all(tree.tet_parent[kids] == ids[:, None])
        # every child is its parent's CHILD_LOCAL pattern over the 10 local vertices
        local = tree.tet_fine_vertices[ids]
        expect = np.take_along_axis(local[:, None, :],
                                    CHILD_LOCAL[tree.child_diagonal[ids]].reshape(len(ids), -1)[:, None, :],
                                    axis=2).reshape(len(ids), 8, 4)
        assert np.array_equal(tree.tets[kids], expect)
        np.testing.assert_allclose(vols[kids].sum(axis=1), vols[ids], rtol=1e-12)
    # each tet of level >= 1 is the child of exactly one parent
    kids = tree.tet_children[tree.tet_children[:, 0] >= 0].ravel()
    assert len(np.unique(kids)) == len(kids) == len(tree.tets) - offs[1]


def test_subdivide_zero_levels():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    d = subdivide(v, np.array([[0, 1, 2, 3]]), 0)
    assert d["tets"].shape == (1, 4) and list(d["level_offsets"]) == [0, 1]


def test_quality_report_levels(tree):
    q = quality_report(tree)
    assert [r["tets"] for r in q] == [24, 192, 1536]
    assert all(r["min_dihedral_deg"] > 20 for r in q)


def test_save_load_round_trip(tree, tree_file):
    back = load_tree(tree_file)
    for name in ("rest_positions", "vertex_level", "vertex_parent_edge", "tets", "level_offsets",
                 "tet_level", "tet_parent", "tet_children", "tet_fine_vertices", "child_diagonal",
                 "valid_range", "density", "youngs", "render_positions", "render_faces",
                 "render_tet", "render_bary"):
        assert np.array_equal(getattr(back, name), getattr(tree, name)), name
        assert getattr(back, name).dtype == getattr(tree, name).dtype, name
    np.testing.assert_allclose(back.C, tree.C, rtol=1e-15)
    assert back.stiffness_description() == tree.stiffness_description()
    assert back.content_hash == tree.content_hash == tree.compute_hash()


# ------------------------------------------------------------------------- bad tree files

def _rewrite(src, dst, change):
    with np.load(src, allow_pickle=False) as npz:
        data = {k: npz[k] for k in npz.files}
    change(data)
    with open(dst, "wb") as fh:
        np.savez_compressed(fh, **data)
    return dst


def _expect(path, *fragments):
    with pytest.raises(TreeFileError) as info:
        load_tree(path)
    msg = str(info.value)
    for f in fragments:
        assert f in msg, msg
    return msg


def test_corrupt_file(tree_file, tmp_path):
    raw = bytearray(tree_file.read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 64] = bytes(b ^ 0xFF for b in raw[mid:mid + 64])
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(bytes(raw))
    _expect(bad, "corrupt or truncated")


def test_truncated_file(tree_file, tmp_path):
    raw = tree_file.read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(raw[: len(raw) // 2])
    _expect(bad, "corrupt or truncated")


def test_not_a_zip_and_missing_file(tmp_path):
    bad = tmp_path / "text.npz"
    bad.write_text("hello")
    _expect(bad, "not a readable tree file")
    _expect(tmp_path / "nope.npz", "no such tree file")


def test_wrong_version(tree_file, tmp_path):
    def change(d):
        meta = json.loads(str(d["meta"]))
        meta["version"] = 99
        d["meta"] = np.array(json.dumps(meta))
    _expect(_rewrite(tree_file, tmp_path / "v99.npz", change), "version 99 is not supported")


def test_wrong_format_name(tree_file, tmp_path):
    def change(d):
        d["meta"] = np.array(json.dumps({"format": "something_else", "version": 1}))
    _expect(_rewrite(tree_file, tmp_path / "fmt.npz", change), "format is 'something_else'")


def test_missing_array(tree_file, tmp_path):
    _expect(_rewrite(tree_file, tmp_path / "missing.npz", lambda d: d.pop("youngs")),
            "missing arrays", "youngs")


def test_nan_in_C(tree_file, tmp_path):
    def change(d):
        d["C"] = d["C"].copy()
        d["C"][5, 0] = np.nan
    _expect(_rewrite(tree_file, tmp_path / "nan.npz", change), "'C'", "non-finite", "[5, 0, 0]")


def test_non_spd_C(tree_file, tmp_path):
    def change(d):
        d["C"] = d["C"].copy()
        d["C"][7] = -d["C"][7]  # negative definite, still symmetric
    _expect(_rewrite(tree_file, tmp_path / "spd.npz", change), "tet 7", "not positive definite")


def test_out_of_range_index(tree_file, tmp_path):
    def change(d):
        d["tets"] = d["tets"].copy()
        d["tets"][3, 2] = len(d["rest_positions"]) + 10
    _expect(_rewrite(tree_file, tmp_path / "index.npz", change), "'tets'", "outside")


def test_bad_child_link(tree_file, tmp_path):
    def change(d):
        d["tet_children"] = d["tet_children"].copy()
        d["tet_children"][0, 0] = 10 ** 7
    _expect(_rewrite(tree_file, tmp_path / "kids.npz", change), "'tet_children'", "outside")


def test_modified_contents_fail_hash(tree_file, tmp_path):
    def change(d):  # another valid triangle order: only the content hash can tell
        d["render_faces"] = d["render_faces"][::-1].copy()
    _expect(_rewrite(tree_file, tmp_path / "hash.npz", change), "content hash mismatch")


def test_write_is_atomic(tree, tmp_path):
    path = tmp_path / "t.npz"
    save_tree(tree, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]   # no temporary file left
    assert zipfile.is_zipfile(path)
    # the mode a plain open() gives, not mkstemp's 0600 (a cached tree another user's node reads)
    umask = os.umask(0o022)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask


def test_two_writers_of_one_path_do_not_share_a_temporary_file(tree, tmp_path, monkeypatch):
    """Two nodes caching one body wrote the same PATH.part: one's rename could publish the other's half file."""
    from tet_adaptive_ros.schema import files
    path = tmp_path / "t.npz"
    names = []

    def slow_write(fh):
        names.append(sorted(p.name for p in tmp_path.iterdir() if p.name.endswith(".part")))
        if len(names) == 1:   # the second writer starts while the first is still writing
            files.write_atomic(path, slow_write)
        fh.write(b"whole")

    files.write_atomic(path, slow_write)
    assert len(names[0]) == 1 and len(names[1]) == 2 and names[1][0].startswith(".t.npz.")
    assert path.read_bytes() == b"whole" and sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]


def test_failed_write_leaves_nothing_behind(tree, tmp_path, monkeypatch):
    """A write that fails (full disk, file size limit, Ctrl-C) keeps the old file and leaves no .part."""
    path = tmp_path / "t.npz"
    save_tree(tree, path)
    before = path.read_bytes()

    def full_disk(fh, **arrays):
        fh.write(b"PK half a file")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez_compressed", full_disk)
    with pytest.raises(OSError, match="No space left"):
        save_tree(tree, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["t.npz"]
    assert path.read_bytes() == before


# ------------------------------------------------------------------------- save_tree writes what load_tree reads

def test_save_casts_exactly_to_the_file_dtypes_on_the_copy_written(tree, tmp_path):
    """``save_tree`` wrote int64 tets as given and stamped a hash: ``load_tree`` then refused the file."""
    import dataclasses
    given = dataclasses.replace(tree, tets=tree.tets.astype(np.int64), tet_level=tree.tet_level.astype(np.int64),
                                density=tree.density.astype(np.float32), content_hash="given")
    path = tmp_path / "cast.npz"
    written = save_tree(given, path)
    back = load_tree(path)
    assert back.content_hash == written == tree.content_hash
    assert back.tets.dtype == np.int32 and back.tet_level.dtype == np.int8 and back.density.dtype == np.float64
    assert np.array_equal(back.tets, tree.tets) and np.array_equal(back.density, tree.density)
    # the caller's object is left as it was: its content (int64 tets) does not have the hash written
    assert given.tets.dtype == np.int64 and given.density.dtype == np.float32 and given.content_hash == "given"


def _int64_beyond_int32(a):
    out = a.astype(np.int64)
    out[-1] = 2 ** 40
    return out


@pytest.mark.parametrize("member, value, fragments", [
    ("simulation", lambda t: json.dumps({"frame_rate": -30}),
     ["'simulation': simulation.frame_rate: must be a number in [0.001, 10000] (Hz), got -30"]),
    ("tets", lambda t: t.tets.astype(np.float64), ["'tets': has dtype float64, expected int32"]),
    ("tet_parent", lambda t: _int64_beyond_int32(t.tet_parent), ["'tet_parent': has dtype int64, expected int32"]),
    ("rest_positions", lambda t: t.rest_positions.astype(np.float32),
     ["'rest_positions'[", "(after casting rest_positions from float32 to float64)"]),
], ids=["simulation", "float64-tets", "int64-beyond-int32", "float32-positions"])
def test_save_refuses_what_load_would_refuse(tree, tmp_path, member, value, fragments):
    """A tree the loader refuses (an invalid simulation block, a dtype no exact cast gives) is not written."""
    import dataclasses
    bad = dataclasses.replace(tree, **{member: value(tree)}, content_hash="given")
    path = tmp_path / "bad.npz"
    with pytest.raises(TreeFileError) as err:
        save_tree(bad, path)
    text = str(err.value)
    assert text.startswith(f"cannot save {path}: ") and "\n" not in text
    assert all(f in text for f in fragments), text
    assert list(tmp_path.iterdir()) == [] and bad.content_hash == "given"


def test_a_recording_given_as_a_tree_file_is_named_so(tmp_path):
    """A recording given to run or to the node's tree_file said 'corrupt or truncated: File is not a zip file'."""
    from tet_adaptive_ros.record.writer import SessionRecorder
    rec = tmp_path / "session.mcap"
    SessionRecorder(rec, fsync=False).close()
    with pytest.raises(TreeFileError) as err:
        load_tree(rec)
    assert str(err.value) == (f"{rec} is an MCAP recording, not a tree file: summarise it with "
                              f"`tet-adaptive report {rec}`; a tree file is the .npz tet-adaptive build writes")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"neither zip nor MCAP")
    with pytest.raises(TreeFileError, match="not a readable tree file .corrupt or truncated"):
        load_tree(junk)
