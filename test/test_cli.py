"""End-to-end tests of the installed ``tet-adaptive`` command: builds, info and bad inputs."""

import io
import json
import os
import shutil
import signal
import subprocess
import threading
from pathlib import Path

import numpy as np
import pytest

from tet_adaptive_ros.mesh.box import box_tets

SCENES = Path(__file__).resolve().parents[1] / "config" / "scenes"


def run(exe, *args, cwd=None):
    return subprocess.run([exe, *map(str, args)], capture_output=True, text=True, timeout=300, cwd=cwd)


def assert_clean_error(proc, code, *fragments):
    assert proc.returncode == code, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout, proc.stderr
    assert proc.stderr.startswith("tet-adaptive: error:") or code == 2 and "usage:" in proc.stderr, proc.stderr
    for f in fragments:
        assert f in proc.stderr, proc.stderr


def write_msh(path, verts, tets):
    lines = ["$MeshFormat", "2.2 0 8", "$EndMeshFormat", "$Nodes", str(len(verts))]
    lines += [f"{i + 1} {x:.17g} {y:.17g} {z:.17g}" for i, (x, y, z) in enumerate(verts)]
    lines += ["$EndNodes", "$Elements", str(len(tets))]
    lines += [f"{i + 1} 4 2 0 1 " + " ".join(str(v + 1) for v in t) for i, t in enumerate(tets)]
    lines += ["$EndElements", ""]
    path.write_text("\n".join(lines))
    return path


@pytest.fixture(scope="module")
def box_tree(tet_adaptive_exe, tmp_path_factory):
    out = tmp_path_factory.mktemp("cli") / "box.tree.npz"
    proc = run(tet_adaptive_exe, "build", "--box", "--box-cells", 4, 1, 1, "--levels", 1,
               "--out", out, "--json", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    return out, json.loads(proc.stdout)


def test_build_box_summary(box_tree):
    out, summary = box_tree
    assert out.exists()
    assert summary["tets_per_level"] == [24, 192]
    assert summary["file_bytes"] == out.stat().st_size
    assert summary["bytes_per_leaf"] == pytest.approx(out.stat().st_size / 192)


def test_build_scene_human_table(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "tiny.yaml"
    scene.write_text("name: tiny\nbody: {kind: box, size: [0.1, 0.05, 0.05], cells: [2, 1, 1]}\n"
                     "levels: 1\nstiffness: {kind: gradient, axis: x, youngs_start: 1e5, youngs_end: 1e6}\n")
    proc = run(tet_adaptive_exe, "build", scene, "--out", tmp_path / "t.npz")
    assert proc.returncode == 0, proc.stderr
    for word in ("tiny", "level", "min dihedral", "max aspect", "estimation", "bytes per leaf"):
        assert word in proc.stdout, proc.stdout


def test_info(tet_adaptive_exe, box_tree):
    out, summary = box_tree
    proc = run(tet_adaptive_exe, "info", out)
    assert proc.returncode == 0, proc.stderr
    assert "content hash " + summary["content_hash"] in proc.stdout
    proc = run(tet_adaptive_exe, "info", out, "--json")
    assert json.loads(proc.stdout)["tets_per_level"] == [24, 192]


def test_info_of_a_scene_or_a_recording_says_what_it_got(tet_adaptive_exe, tmp_path):
    """A scene given to info: 'not a readable tree file (corrupt or truncated: File is not a zip file)', exit 3."""
    scene = tmp_path / "x.yaml"
    scene.write_text("body: {kind: box, cells: [1, 1, 1]}\nlevels: 0\n")
    proc = run(tet_adaptive_exe, "info", scene)
    assert_clean_error(proc, 2, f"{scene} is a scene, not a tree file",
                       f"tet-adaptive build {scene} --out x.tree.npz")
    assert len(proc.stderr.splitlines()) == 1 and "corrupt" not in proc.stderr
    from tet_adaptive_ros.record.writer import SessionRecorder
    rec = tmp_path / "session.bin"   # known by its content, whatever its name
    SessionRecorder(rec, fsync=False).close()
    proc = run(tet_adaptive_exe, "info", rec)
    assert_clean_error(proc, 2, f"{rec} is an MCAP recording, not a tree file", f"tet-adaptive report {rec}")
    assert len(proc.stderr.splitlines()) == 1


def test_run_of_a_recording_says_what_info_says(tmp_path, capsys):
    """``run REC.mcap`` said 'not a readable tree file (corrupt or truncated: File is not a zip file)'."""
    from tet_adaptive_ros import cli
    from tet_adaptive_ros.record.writer import SessionRecorder
    rec = tmp_path / "session.mcap"
    SessionRecorder(rec, fsync=False).close()
    assert cli.main(["run", str(rec), "--duration", "0.1", "--no-progress"]) == 3
    err = capsys.readouterr().err
    assert err.startswith(f"tet-adaptive: error: {rec} is an MCAP recording, not a tree file: summarise it with "
                          f"`tet-adaptive report {rec}`") and len(err.splitlines()) == 1, err
    assert "zip" not in err and "corrupt" not in err


def test_a_mesh_the_scene_does_not_use_is_warned_about(tet_adaptive_exe, box_tree, tmp_path):
    """Warn in run and schema --check about a --mesh their scene has no ${mesh} for (they passed it silently)."""
    from tet_adaptive_ros.scene import unused_mesh

    scene = tmp_path / "small.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [2, 1, 1]}\nlevels: 0\n"
                     "simulation: {fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]}\n")
    mesh = tmp_path / "unused.obj"
    mesh.write_text("v 0 0 0\n")
    warning = "tet-adaptive: warning: " + unused_mesh(scene, mesh)   # the node's helper, the same words
    for args in (("schema", "--check", scene, "--mesh", mesh),
                 ("run", scene, "--mesh", mesh, "--duration", 0.05, "--no-progress")):
        proc = run(tet_adaptive_exe, *args)
        assert proc.returncode == 0, proc.stderr
        assert warning in proc.stderr and "build --mesh replaces" in proc.stderr, proc.stderr
    proc = run(tet_adaptive_exe, "run", box_tree[0], "--mesh", mesh, "--duration", 0.05, "--no-progress")
    assert proc.returncode == 0 and f"mesh {mesh} is not used: {box_tree[0]} is a tree file" in proc.stderr
    bunny = tmp_path / "bunny.yaml"   # a scene with ${mesh}: no warning
    bunny.write_text((SCENES / "bunny.yaml").read_text())
    proc = run(tet_adaptive_exe, "schema", "--check", bunny, "--mesh", mesh)
    assert proc.returncode == 0 and "not used" not in proc.stderr, proc.stderr


def test_bunny_scene_with_mesh_argument(tet_adaptive_exe, models_dir, tmp_path):
    proc = run(tet_adaptive_exe, "build", "config/scenes/bunny.yaml", "--mesh", models_dir / "bunny_sofa_2.7k.stl",
               "--cells", 3, "--levels", 1, "--out", tmp_path / "b.npz", "--json",
               cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]))
    assert proc.returncode == 0, proc.stderr
    assert json.loads(proc.stdout)["render_vertices"] == 1366


# ----------------------------------------------------------------------------- bad input

def test_missing_mesh(tet_adaptive_exe, tmp_path):
    assert_clean_error(run(tet_adaptive_exe, "build", "--mesh", tmp_path / "nope.obj", "--out", tmp_path / "x.npz"),
                       2, "no such mesh file")


def test_bad_mesh_flag_values_name_the_flag(tet_adaptive_exe, models_dir, tmp_path):
    mesh = models_dir / "bunny_sofa_2.7k.stl"
    for flag, value, why in (("--cells", "0", "must be an integer in [1, 1024], got 0"),
                             ("--fit-size", "-1", "got -1")):
        proc = run(tet_adaptive_exe, "build", "--mesh", mesh, flag, value, "--out", tmp_path / "x.npz")
        assert_clean_error(proc, 2, f"{flag}: ")
        assert why in proc.stderr and "mesh flags" not in proc.stderr, proc.stderr


def test_scene_needs_mesh(tet_adaptive_exe, tmp_path):
    import pathlib
    scene = pathlib.Path(__file__).resolve().parents[1] / "config" / "scenes" / "bunny.yaml"
    assert_clean_error(run(tet_adaptive_exe, "build", scene, "--out", tmp_path / "x.npz"), 2, "--mesh")


def test_non_watertight_mesh(tet_adaptive_exe, tmp_path):
    # a cube with its top face missing
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    f = [[1, 3, 2], [1, 4, 3], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 4, 8], [3, 8, 7], [4, 1, 5], [4, 5, 8]]
    obj = tmp_path / "open_cube.obj"
    obj.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in v) + "".join(f"f {a} {b} {c}\n" for a, b, c in f))
    assert_clean_error(run(tet_adaptive_exe, "build", "--mesh", obj, "--out", tmp_path / "x.npz"),
                       2, "watertight", "boundary edges")


def test_unreadable_tet_file(tet_adaptive_exe, tmp_path):
    bad = tmp_path / "garbage.msh"
    bad.write_bytes(b"\x00\x01 this is not a mesh \xff\xfe\n")
    assert_clean_error(run(tet_adaptive_exe, "build", "--tetmesh", bad, "--out", tmp_path / "x.npz"), 2, "garbage.msh")


def test_inverted_tets(tet_adaptive_exe, tmp_path):
    verts, tets = box_tets(size=(1, 1, 1), cells=(2, 1, 1))
    tets = tets.copy()
    tets[3] = tets[3][[0, 2, 1, 3]]  # one tet flipped among good ones
    msh = write_msh(tmp_path / "flipped.msh", verts, tets)
    assert_clean_error(run(tet_adaptive_exe, "build", "--mesh", msh, "--out", tmp_path / "x.npz"),
                       2, "inverted tets", "1 of 12")
    good = write_msh(tmp_path / "good.msh", verts, box_tets(size=(1, 1, 1), cells=(2, 1, 1))[1])
    proc = run(tet_adaptive_exe, "build", "--tetmesh", good, "--levels", 1, "--out", tmp_path / "g.npz")
    assert proc.returncode == 0, proc.stderr


@pytest.mark.parametrize("spec, fragment", [("constant:-1e5", "youngs"), ("constant:nan", "youngs"),
                                            ("gradient:x:1e5:-1e4", "youngs_end"),
                                            ("constant", "cannot parse"),
                                            # extra fields were dropped, '' gave the default modulus
                                            ("constant:1e6,0.3,5", "cannot parse --stiffness 'constant:1e6,0.3,5'"),
                                            ("gradient:x:1e5:1e6:0:1:7", "cannot parse"),
                                            ("", "cannot parse --stiffness ''"),
                                            ("{dir}/empty.yaml", "the stiffness file {dir}/empty.yaml is empty")])
def test_bad_stiffness_flag(tet_adaptive_exe, tmp_path, spec, fragment):
    (tmp_path / "empty.yaml").write_text("")
    spec, fragment = spec.replace("{dir}", str(tmp_path)), fragment.replace("{dir}", str(tmp_path))
    assert_clean_error(run(tet_adaptive_exe, "build", "--box", "--stiffness", spec, "--out", tmp_path / "x.npz"),
                       2, fragment)
    assert not (tmp_path / "x.npz").exists()


def test_build_checks_the_leaf_limit_on_the_body_its_flags_make(tet_adaptive_exe, tmp_path):
    """--box-cells 2 1 1 --levels 0 --max-leaves 100 was refused for the default box's 98304 leaves."""
    out = tmp_path / "x.npz"
    proc = run(tet_adaptive_exe, "build", "--box", "--box-cells", 2, 1, 1, "--levels", 1, "--max-leaves", 96,
               "--no-progress", "--out", out)
    assert proc.returncode == 0 and out.is_file(), proc.stderr
    assert_clean_error(run(tet_adaptive_exe, "build", "--box", "--box-cells", 2, 1, 1, "--levels", 1, "--max-leaves",
                           95, "--no-progress", "--out", tmp_path / "y.npz"),
                       2, "12 base tets x 8^1 = 96 leaves", "above the limit of 95 leaves")
    scene = tmp_path / "big.yaml"   # a scene file's own size is not what is built once --levels lowers it
    scene.write_text("body: {kind: box, cells: [16, 4, 4]}\nlevels: 2\n")
    proc = run(tet_adaptive_exe, "build", scene, "--levels", 0, "--max-leaves", 1536, "--no-progress", "--out", out)
    assert proc.returncode == 0, proc.stderr


def test_nan_somewhere_in_voxel_stiffness(tet_adaptive_exe, tmp_path):
    grid = np.full((4, 2, 2), 1e5)
    grid[2, 1, 0] = np.nan
    np.save(tmp_path / "field.npy", grid)
    (tmp_path / "stiff.yaml").write_text("kind: voxel\nfile: field.npy\nbounds: [[0, 0, 0], [0.4, 0.1, 0.1]]\n")
    assert_clean_error(run(tet_adaptive_exe, "build", "--box", "--stiffness", tmp_path / "stiff.yaml",
                           "--out", tmp_path / "x.npz"), 2, "NaN")


def test_region_with_negative_stiffness_in_scene(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "neg.yaml"
    scene.write_text("body: {kind: box}\nlevels: 1\nstiffness:\n  kind: regions\n  youngs: 1e5\n  regions:\n"
                     "    - {name: bad, shape: sphere, center: [0.2, 0.05, 0.05], radius: 0.02, youngs: -1e4}\n")
    assert_clean_error(run(tet_adaptive_exe, "build", scene, "--out", tmp_path / "x.npz"), 2,
                       "stiffness.regions[0].youngs: must be a number in [1, 1e12] (Pa), got -10000.0")


def test_unknown_scene_key(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "typo.yaml"
    scene.write_text("body: {kind: box, cell: [2, 1, 1]}\n")
    assert_clean_error(run(tet_adaptive_exe, "build", scene, "--out", tmp_path / "x.npz"), 2, "body.cell: unknown key")


def test_corrupt_tree_file(tet_adaptive_exe, box_tree, tmp_path):
    raw = bytearray(box_tree[0].read_bytes())
    mid = len(raw) // 2
    raw[mid:mid + 32] = b"\x00" * 32
    bad = tmp_path / "corrupt.npz"
    bad.write_bytes(bytes(raw))
    assert_clean_error(run(tet_adaptive_exe, "info", bad), 3, "corrupt")


def test_truncated_tree_file(tet_adaptive_exe, box_tree, tmp_path):
    raw = box_tree[0].read_bytes()
    bad = tmp_path / "truncated.npz"
    bad.write_bytes(raw[: len(raw) // 2])
    assert_clean_error(run(tet_adaptive_exe, "info", bad), 3, "truncated")
    assert_clean_error(run(tet_adaptive_exe, "info", tmp_path / "none.npz"), 3, "no such tree file")


def test_usage_errors(tet_adaptive_exe, tmp_path):
    proc = run(tet_adaptive_exe, "build")  # --out is required
    assert proc.returncode == 2 and "Traceback" not in proc.stderr and "--out" in proc.stderr
    assert_clean_error(run(tet_adaptive_exe, "build", "--box", "--levels", 12, "--out", tmp_path / "x.npz"),
                       2, "levels")
    assert_clean_error(run(tet_adaptive_exe, "build", "--box", "--out", tmp_path / "no" / "dir" / "x.npz",
                           "--box-cells", 1, 1, 1, "--levels", 0), 2, "does not exist")


# ------------------------------------------------------------------------------- run

def test_run_tree_prints_per_second_summary_and_json(tet_adaptive_exe, box_tree, tmp_path):
    out, _ = box_tree
    stats = tmp_path / "run.json"
    proc = run(tet_adaptive_exe, "run", out, "--duration", 1.0, "--frame-rate", 30, "--json", stats)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("t=")]
    assert len(lines) == 1 and "tets" in lines[0] and "substeps" in lines[0]
    assert "real time" in proc.stdout
    data = json.loads(stats.read_text())
    assert len(data["frames"]) == 30
    assert data["frames"][-1]["time"] == pytest.approx(1.0)
    for f in data["frames"]:
        assert f["substeps"] * f["dt"] == pytest.approx(1 / 30, rel=1e-9)
    # the box scene's wall holds it, gravity bends it: the same run twice is bitwise equal
    again = tmp_path / "again.json"
    run(tet_adaptive_exe, "run", out, "--duration", 1.0, "--frame-rate", 30, "--json", again)
    assert json.loads(again.read_text())["frames"][-1]["max_strain"] == data["frames"][-1]["max_strain"]


def test_run_scene_in_pinned_mode(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "small.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [4, 1, 1]}\nlevels: 1\n"
                     "simulation:\n  gravity: [0, 0, -9.81]\n"
                     "  fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]\n")
    proc = run(tet_adaptive_exe, "run", scene, "--duration", 0.5, "--mode", "finest", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "finest front" in proc.stderr
    # level 0 as quadratic tets: 24 of them over the leaves' vertices
    proc = run(tet_adaptive_exe, "run", scene, "--duration", 0.5, "--mode", "level", "--level", 0,
               "--element", "quadratic", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "level front, 24 quadratic tets" in proc.stderr and " 24/0 " in proc.stdout
    # and as an adaptive front of them (a one-level tree: level 0 is the last with finer vertices)
    proc = run(tet_adaptive_exe, "run", scene, "--duration", 0.2, "--element", "quadratic", "--no-progress")
    assert proc.returncode == 0, proc.stderr
    assert "adaptive front, 24 quadratic tets" in proc.stderr


def test_run_takes_the_scenes_duration(tet_adaptive_exe, tmp_path):
    # simulation.duration was accepted and kept, but run simulated its own 2 s whatever it said
    scene = tmp_path / "timed.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [2, 1, 1]}\nlevels: 0\n"
                     "simulation:\n  duration: 0.25\n  frame_rate: 20\n"
                     "  fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]\n")
    tree = tmp_path / "timed.npz"
    assert run(tet_adaptive_exe, "build", scene, "--out", tree).returncode == 0
    for source in (scene, tree):  # the tree file keeps the scene's simulation block
        out = tmp_path / "timed.json"
        proc = run(tet_adaptive_exe, "run", source, "--json", out, "--no-progress")
        assert proc.returncode == 0, proc.stderr
        data = json.loads(out.read_text())
        assert data["duration"] == 0.25 and len(data["frames"]) == 5
        assert data["frames"][-1]["time"] == pytest.approx(0.25)
    proc = run(tet_adaptive_exe, "run", tree, "--duration", 0.1, "--json", out, "--no-progress")
    assert proc.returncode == 0 and len(json.loads(out.read_text())["frames"]) == 2
    # a scene duration shorter than a frame is said as the scene's
    scene.write_text(scene.read_text().replace("duration: 0.25", "duration: 0.01"))
    assert_clean_error(run(tet_adaptive_exe, "run", scene, "--no-progress"), 2,
                       "the scene's simulation.duration 0.01 s is shorter than one frame at 20 Hz")


@pytest.mark.parametrize("args, code, fragment", [
    (["run", "/nonexistent/tree.npz"], 3, "no such tree file"),
    (["run", "{tree}", "--duration", "-1"], 2, "duration"),
    # inf read 'must be positive, got inf': the range, from the schema's simulation.duration
    (["run", "{tree}", "--duration", "inf"], 2, "--duration: must be a number in (0, 1e7] (s), got inf"),
    (["run", "{tree}", "--duration", "nan"], 2, "--duration: must be a number in (0, 1e7] (s), got nan"),
    (["demo", "--duration", "inf", "--out", "{dir}/demo"], 2, "--duration: must be a number in (0, 1e7] (s), got inf"),
    (["run", "{tree}", "--mode", "level", "--level", "7"], 2, "simulation.level: must be an integer in [0, 4], got 7"),
    (["run", "{tree}", "--mode", "finest", "--element", "quadratic"], 2,
     "simulation.element: quadratic elements need mode: level or adaptive"),
    # said before any work: out of the schema's range (1e-4 Hz would step one 10000 s frame), shorter than a frame
    (["run", "{tree}", "--frame-rate", "1e-4"], 2, "--frame-rate: simulation.frame_rate: must be a number in "
                                                   "[0.001, 10000] (Hz), got 0.0001"),
    (["run", "{tree}", "--frame-rate", "2e4"], 2, "must be a number in [0.001, 10000]"),
    (["run", "{tree}", "--frame-rate", "0.01", "--duration", "1"], 2, "shorter than one frame"),
    (["run", "{tree}", "--json", "/nonexistent/x.json"], 2,
     "cannot write the JSON file /nonexistent/x.json: the folder /nonexistent does not exist"),
    (["run", "{tree}", "--json", "{dir}"], 2, "cannot write the JSON file {dir}: it is a directory"),
    (["run", "{tree}", "--record", "{dir}"], 2, "cannot write the recording {dir}: it is a directory"),
])
def test_run_bad_input(tet_adaptive_exe, box_tree, args, code, fragment):
    out, _ = box_tree
    args = [a.replace("{tree}", str(out)).replace("{dir}", str(out.parent)) for a in args]
    assert_clean_error(run(tet_adaptive_exe, *args), code, fragment.replace("{dir}", str(out.parent)))


def test_bad_simulation_block_fails_at_build(tet_adaptive_exe, tmp_path):
    scene = tmp_path / "bad.yaml"
    scene.write_text("body: {kind: box, cells: [2, 1, 1]}\nlevels: 1\nsimulation: {mode: fastest}\n")
    assert_clean_error(run(tet_adaptive_exe, "build", scene, "--out", tmp_path / "x.npz"), 2, "simulation.mode")


# ------------------------------------------------------------- outputs never replace inputs

@pytest.fixture(scope="module")
def recording(tet_adaptive_exe, box_tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("rec") / "s6.mcap"
    proc = run(tet_adaptive_exe, "run", box_tree[0], "--duration", 0.1, "--frame-rate", 30, "--record", out)
    assert proc.returncode == 0, proc.stderr
    return out


def _inputs(tmp_path, box_tree, recording):
    """Copy every input a case reads into tmp_path; return {name: path}."""
    shutil.copy(box_tree[0], tmp_path / "small.npz")
    shutil.copy(recording, tmp_path / "s6.mcap")
    (tmp_path / "victim.yaml").write_text("body: {kind: box, size: [0.1, 0.05, 0.05], cells: [2, 1, 1]}\nlevels: 1\n")
    verts, tets = box_tets((0.1, 0.05, 0.05), (2, 1, 1))
    write_msh(tmp_path / "body.msh", verts, tets)
    (tmp_path / "meshed.yaml").write_text("body: {kind: tetmesh, path: body.msh}\nlevels: 0\n")
    (tmp_path / "stiff.yaml").write_text("kind: constant\nyoungs: 2.0e+5\n")
    (tmp_path / "push.yaml").write_text("commands:\n  - at: 0.05\n    wrench: {handle: tip, force: [0, 0, -3]}\n")
    (tmp_path / "cmp").mkdir()
    shutil.copy(recording, tmp_path / "cmp" / "compare.json")
    (tmp_path / "rep").mkdir()
    shutil.copy(recording, tmp_path / "rep" / "summary.json")
    (tmp_path / "link.yaml").symlink_to("victim.yaml")
    os.link(tmp_path / "small.npz", tmp_path / "hard.npz")
    return {p.name: p for p in tmp_path.rglob("*") if p.is_file()}


@pytest.mark.parametrize("args, what", [
    (["build", "victim.yaml", "--out", "victim.yaml"], "--out needs a new output file, not the scene file itself"),
    (["build", "victim.yaml", "--out", "../{tmp}/victim.yaml"], "not the scene file itself"),  # another spelling
    (["build", "victim.yaml", "--out", "link.yaml"], "not the scene file itself"),  # a symlink to it
    (["build", "meshed.yaml", "--out", "body.msh"], "--out needs a new output file, not the mesh file itself"),
    (["build", "--tetmesh", "body.msh", "--out", "body.msh"], "not the tet mesh file itself"),
    (["build", "--box", "--stiffness", "stiff.yaml", "--out", "stiff.yaml"], "not the stiffness file itself"),
    (["run", "small.npz", "--record", "small.npz"], "--record needs a new output file, not the tree file itself"),
    (["run", "small.npz", "--json", "small.npz"], "--json needs a new output file, not the tree file itself"),
    (["run", "small.npz", "--json", "hard.npz"], "not the tree file itself"),  # a hard link to it
    (["run", "victim.yaml", "--json", "./victim.yaml"], "not the scene file itself"),
    (["run", "meshed.yaml", "--record", "body.msh"], "not the mesh file itself"),
    (["run", "small.npz", "--commands", "push.yaml", "--record", "push.yaml"], "not the commands file itself"),
    (["run", "small.npz", "--json", "both.out", "--record", "both.out"], "is also the --json output"),
    (["replay", "s6.mcap", "--record", "s6.mcap"], "--record needs a new output file, not the input recording"),
    (["replay", "s6.mcap", "--tree", "small.npz", "--record", "small.npz"], "not the tree file itself"),
    (["replay", "cmp/compare.json", "--compare", "full", "--out", "cmp"], "--out needs a new output file"),
    (["report", "rep/summary.json", "--out", "rep"], "--out needs a new output file, not the input recording"),
    (["recover", "s6.mcap", "./s6.mcap"], "recover needs a new output file, not the input recording itself"),
    (["node", "--tree", "small.npz", "--record", "small.npz"], "not the tree file itself"),
])
def test_outputs_never_replace_inputs(tet_adaptive_exe, box_tree, recording, tmp_path, args, what):
    files = _inputs(tmp_path, box_tree, recording)
    before = {name: p.read_bytes() for name, p in files.items()}
    args = [a.replace("{tmp}", tmp_path.name) for a in args]
    proc = run(tet_adaptive_exe, *args, cwd=tmp_path)
    assert_clean_error(proc, 2, what)
    assert len(proc.stderr.splitlines()) == 1, proc.stderr
    after = {p.name: p.read_bytes() for p in tmp_path.rglob("*") if p.is_file()}
    assert after == before  # nothing new, nothing changed


# ------------------------------------------------------------------- Ctrl-C during run

@pytest.mark.parametrize("record", [False, True])
def test_run_interrupted_writes_the_frames_so_far(tet_adaptive_exe, box_tree, tmp_path, record):
    out_json, mcap = tmp_path / "int.json", tmp_path / "int.mcap"
    args = [tet_adaptive_exe, "run", str(box_tree[0]), "--duration", "600", "--frame-rate", "30",
            "--json", str(out_json)] + (["--record", str(mcap)] if record else [])
    # SIGINT at its default in the child: a suite started in the background of a non-interactive
    # shell ignores SIGINT, the child inherits that, and Python then installs no KeyboardInterrupt
    proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    watchdog = threading.Timer(240, proc.kill)
    watchdog.start()
    try:
        for line in proc.stdout:  # the first simulated second's line: the run has started
            if line.startswith("t="):
                break
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=120)
    finally:
        watchdog.cancel()
    assert proc.returncode == 130, err
    assert "Traceback" not in err and err.rstrip().endswith("tet-adaptive: interrupted"), err
    data = json.loads(out_json.read_text())
    assert data["interrupted"] is True and data["duration"] == 600
    frames = data["frames"]
    assert len(frames) >= 30
    assert data["simulated_seconds"] == frames[-1]["time"] < 600
    assert frames[29]["time"] == pytest.approx(1.0)
    assert data["seconds"][0]["frames"] == 30 and sum(s["frames"] for s in data["seconds"]) == len(frames)
    assert data["wall_seconds"] > 0 and "startup_seconds" in data
    assert f"interrupted at t={data['simulated_seconds']:.3f} of 600 s" in err
    if record:
        from tet_adaptive_ros.record.reader import open_recording
        rec = open_recording(mcap)  # closed whole: no --allow-incomplete needed
        assert rec.complete and rec.message_count > 0


def test_run_json_says_not_interrupted(tet_adaptive_exe, box_tree, tmp_path):
    out_json = tmp_path / "run.json"
    proc = run(tet_adaptive_exe, "run", box_tree[0], "--duration", 0.2, "--frame-rate", 30, "--json", out_json)
    assert proc.returncode == 0, proc.stderr
    data = json.loads(out_json.read_text())
    assert data["interrupted"] is False and data["simulated_seconds"] == pytest.approx(0.2)


# --------------------------------------------------------------- progress on a slow run

def _frame(t, wall=0.5):
    return {"time": t, "tets_per_level": [24, 0], "substeps": 10, "wall_time": wall, "refinements": 0,
            "coarsenings": 0, "hanging": 0, "max_strain": 0.01, "guard_events": 0}


def test_run_progress_lines_on_wall_time():
    from tet_adaptive_ros.cli import RunProgress

    now = [100.0]
    out, seconds = io.StringIO(), []
    progress = RunProgress(1.0, 10, on_second=seconds.append, interval=5.0, clock=lambda: now[0], out=out)
    lines = []
    for i in range(1, 13):  # 2 s of wall time a frame: 0.05x real time
        now[0] += 2.0
        progress.frame(_frame(i / 10))
        lines.append(out.getvalue().splitlines())
    # a line once 5 s passed without one (frames 3, 6, 9), none right after a second's own line (10)
    assert [len(x) for x in lines] == [0, 0, 1, 1, 1, 2, 2, 2, 3, 3, 3, 3]
    first = lines[2][0]
    assert first.startswith("tet-adaptive: progress: t=0.300 of 1 s simulated (30 %)"), first
    assert "0.05x real time" in first and "6.0 s wall" in first and "about 14 s left" in first, first
    assert "about 2 min left" not in first and len(seconds) == 1
    assert [s["frames"] for s in progress.finish()] == [10, 2] and len(seconds) == 2

    quiet, now[0] = io.StringIO(), 0.0  # asked to be quiet: no line, however slow
    progress = RunProgress(1.0, 10, interval=5.0, progress=False, clock=lambda: now[0], out=quiet)
    for i in range(1, 6):
        now[0] += 100.0
        progress.frame(_frame(i / 10))
    assert quiet.getvalue() == ""

    fast, now[0] = io.StringIO(), 0.0  # a fast run prints nothing but its seconds
    progress = RunProgress(1.0, 10, interval=5.0, clock=lambda: now[0], out=fast)
    for i in range(1, 11):
        now[0] += 0.01
        progress.frame(_frame(i / 10))
    assert fast.getvalue() == ""


def test_run_prints_progress_on_stderr(box_tree, monkeypatch, capsys):
    from tet_adaptive_ros import cli

    monkeypatch.setattr(cli, "PROGRESS_INTERVAL_S", 0.0)  # a line after every frame, whatever the machine's speed
    assert cli.main(["run", str(box_tree[0]), "--duration", "0.1", "--frame-rate", "30"]) == 0
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.startswith("tet-adaptive: progress: ")]
    assert len(lines) == 3, captured.err  # one a frame
    assert "of 0.1 s simulated" in lines[0] and "x real time" in lines[0] and "left" in lines[0]
    assert "progress" not in captured.out
    assert cli.main(["run", str(box_tree[0]), "--duration", "0.1", "--frame-rate", "30", "--no-progress"]) == 0
    assert "progress" not in capsys.readouterr().err


def test_sim_node_without_rclpy_is_one_line_and_exit_2(monkeypatch, capsys):
    """The sim_node entry point on a machine without ROS 2: one line, not the ModuleNotFoundError traceback."""
    import importlib.util

    from tet_adaptive_ros import ros
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec", lambda name, *a: None if name == "rclpy" else real(name, *a))
    with pytest.raises(SystemExit) as exc:
        ros.run()
    err = capsys.readouterr().err
    assert exc.value.code == 2 and err.startswith("sim_node: error: the node needs rclpy") and err.count("\n") == 1


def test_demo_into_a_folder_the_system_refuses_is_one_line(tet_adaptive_exe):
    r = subprocess.run([tet_adaptive_exe, "demo", "--out", "/proc/tet_adaptive_demo"], capture_output=True, text=True,
                       timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().splitlines()[-1].startswith("tet-adaptive: error: cannot create the demo folder")


# ------------------------------------------------- outputs that are not regular files

def _special_outputs(tmp_path):
    """Return {kind: path}: a FIFO, and a device node (a copy of /dev/null's) where mknod is allowed."""
    made = {"FIFO (named pipe)": tmp_path / "fifo"}
    os.mkfifo(made["FIFO (named pipe)"])
    try:
        os.mknod(tmp_path / "nulldev", 0o666 | __import__("stat").S_IFCHR, os.makedev(1, 3))
        made["character device"] = tmp_path / "nulldev"
    except (OSError, AttributeError):  # not root, or no mknod: the FIFO case still runs
        pass
    return made


@pytest.mark.parametrize("args", [
    ["recover", "{rec}", "{out}"],
    ["run", "{tree}", "--duration", 0.1, "--record", "{out}"],
])
def test_a_recording_into_a_fifo_or_a_device_is_refused(tet_adaptive_exe, box_tree, recording, tmp_path, args):
    """An MCAP recording is written at offsets it seeks back to: a FIFO or device cannot hold it, nor replace it."""
    for kind, special in _special_outputs(tmp_path).items():
        subs = {"{out}": special, "{rec}": recording, "{tree}": box_tree[0]}
        proc = subprocess.run([tet_adaptive_exe, *(str(subs.get(a, a)) for a in args)], capture_output=True,
                              text=True, timeout=60)
        assert_clean_error(proc, 2, f"{special}: it is a {kind}, not a regular file")
        assert len(proc.stderr.splitlines()) == 1, proc.stderr
        assert not __import__("stat").S_ISREG(os.stat(special).st_mode)  # still the FIFO or the device node
        assert not list(special.parent.glob("*.part")) and not list(special.parent.glob(".*.part"))


def _drain(fifo):
    """Start reading ``fifo`` in a thread; return a function that gives what was read (b"" if nothing came)."""
    got = []
    reader = threading.Thread(target=lambda: got.append(Path(fifo).read_bytes()), daemon=True)
    reader.start()

    def result():
        reader.join(timeout=60)
        if reader.is_alive():   # nobody opened it for writing: open it ourselves so that the reader ends
            os.close(os.open(fifo, os.O_WRONLY | os.O_NONBLOCK))
            reader.join(timeout=10)
        return got[0] if got else b""
    return result


@pytest.mark.parametrize("args, check", [
    (["build", "--box", "--box-cells", 2, 1, 1, "--levels", 0, "--no-progress", "--out", "{out}"], "tree"),
    (["run", "{tree}", "--duration", 0.1, "--no-progress", "--json", "{out}"], "json"),
    (["report", "{rec}", "--out", "{dir}"], "png"),
])
def test_an_output_that_is_a_fifo_or_a_device_is_written_into(tet_adaptive_exe, box_tree, recording, tmp_path, args,
                                                              check):
    """``--json /dev/stdout``, ``--out /dev/null``, a pipe: written into as a stream, never replaced by a file.

    They were refused (a rename over them would have replaced the device node, as root /dev/null).
    """
    import stat
    for kind, special in _special_outputs(tmp_path).items():
        folder = tmp_path / f"rep_{special.name}"
        folder.mkdir()
        if "{dir}" in args:  # report writes report.png into its folder: that one is the FIFO or device
            os.rename(special, folder / "report.png")
            special = folder / "report.png"
        read = _drain(special) if stat.S_ISFIFO(os.stat(special).st_mode) else (lambda: None)
        subs = {"{out}": special, "{rec}": recording, "{tree}": box_tree[0], "{dir}": folder}
        proc = subprocess.run([tet_adaptive_exe, *(str(subs.get(a, a)) for a in args)], capture_output=True,
                              text=True, timeout=120)
        data = read()
        assert proc.returncode == 0, proc.stderr
        assert not stat.S_ISREG(os.stat(special).st_mode)   # still the FIFO or the device node
        assert not list(special.parent.glob("*.part")) and not list(special.parent.glob(".*.part"))
        if data is None:   # a device: what went in is gone
            continue
        if check == "tree":
            np.load(io.BytesIO(data))["meta"]   # a whole .npz, streamed (zip data descriptors)
            assert "written as a stream" in proc.stdout
        elif check == "json":
            assert json.loads(data)["simulated_seconds"] == pytest.approx(0.1)
        else:
            assert data.startswith(b"\x89PNG")


def test_json_into_a_redirected_dev_stdout_goes_after_what_was_printed(tet_adaptive_exe, box_tree, tmp_path):
    """``run --json /dev/stdout > out.txt``: the JSON goes on after the run's lines, not over them."""
    out = tmp_path / "out.txt"
    with open(out, "w") as fh:
        proc = subprocess.run([tet_adaptive_exe, "run", str(box_tree[0]), "--duration", "0.1", "--no-progress",
                               "--json", "/dev/stdout"], stdout=fh, stderr=subprocess.PIPE, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    text = out.read_text()
    head, _, body = text.partition("\n{")
    assert head.startswith("t=") and "real time" in head
    assert json.loads("{" + body)["simulated_seconds"] == pytest.approx(0.1)


# ------------------------------------------------------------------- a full disk

#: run the CLI with a file size limit: a write past it fails as on a full disk (EFBIG, not ENOSPC)
SIZE_LIMITED = r"""
import resource, signal, sys
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
limit = int(sys.argv.pop(1))
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))
from tet_adaptive_ros.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _size_limited(limit, *args, **kw):
    import sys
    return subprocess.run([sys.executable, "-c", SIZE_LIMITED, str(limit), *map(str, args)], capture_output=True,
                          text=True, timeout=300, **kw)


def test_run_json_onto_a_full_disk_is_one_line_and_leaves_nothing(box_tree, tmp_path):
    out = tmp_path / "run.json"
    proc = _size_limited(2000, "run", box_tree[0], "--duration", 0.5, "--json", out, "--no-progress")
    assert proc.returncode == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert proc.stderr.splitlines()[-1] == f"tet-adaptive: error: cannot write {out}: File too large", proc.stderr
    assert list(tmp_path.iterdir()) == []  # no half-written JSON, no .part


def test_report_figures_onto_a_full_disk_are_one_line(recording, tmp_path):
    proc = _size_limited(5000, "report", recording, "--out", tmp_path / "rep")
    assert_clean_error(proc, 1, f"cannot write {tmp_path / 'rep' / 'report.png'}: File too large")
    assert list((tmp_path / "rep").iterdir()) == []  # no truncated PNG


def test_recover_onto_a_full_disk_is_one_line(recording, tmp_path):
    out = tmp_path / "fixed.mcap"
    proc = _size_limited(2000, "recover", recording, out)
    assert_clean_error(proc, 2, f"cannot write {out}: File too large")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="no /dev/full")
@pytest.mark.parametrize("args", [["info", "{tree}", "--json"], ["info", "{tree}"], ["report", "{rec}", "--json"]])
def test_stdout_onto_a_full_disk_is_one_line(tet_adaptive_exe, box_tree, recording, tmp_path, args):
    """Redirected to /dev/full (only opened for writing, never replaced), stdout fails on one line, exit 1."""
    subs = {"{tree}": box_tree[0], "{rec}": recording}
    args = [str(subs.get(a, a)) for a in args] + (["--out", str(tmp_path / "rep")] if args[0] == "report" else [])
    with open("/dev/full", "w") as full:
        proc = subprocess.run([tet_adaptive_exe, *args], stdout=full, stderr=subprocess.PIPE, text=True, timeout=120)
    assert proc.returncode == 1, proc.stderr
    assert proc.stderr == "tet-adaptive: error: cannot write the standard output: No space left on device\n"


# ------------------------------------------------------------------ strict JSON

def test_json_written_is_strict_with_nan_and_inf(tmp_path):
    """NaN/inf (a guard event's max strain) are written as null: JSON.parse and jq accept the file."""
    from tet_adaptive_ros.cli import write_json
    from tet_adaptive_ros.schema.files import json_text

    data = {"max_strain": float("nan"), "peak": [np.float64("inf"), 1.5], "arr": np.array([np.nan, 2.0])}
    write_json(tmp_path / "x.json", data)

    def refuse(c):
        raise ValueError(c)
    for text in ((tmp_path / "x.json").read_text(), json_text(data)):
        assert json.loads(text, parse_constant=refuse) == {"max_strain": None, "peak": [None, 1.5],
                                                           "arr": [None, 2.0]}


def test_an_all_nan_second_aggregates_without_a_numpy_warning():
    import warnings

    from tet_adaptive_ros.runner import aggregate_second

    frames = [dict(_frame(t / 30), max_strain=float("nan")) for t in range(1, 4)]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        agg = aggregate_second(frames)
    assert np.isnan(agg["max_strain"])
    assert aggregate_second([_frame(0.1), dict(_frame(0.2), max_strain=float("nan"))])["max_strain"] == 0.01


def test_run_warns_about_settings_without_effect(tet_adaptive_exe, tmp_path):
    """integrator.steps_per_frame under explicit and level with mode finest ran without a word."""
    from tet_adaptive_ros.sim.config import ineffective_settings

    scene = tmp_path / "explicit.yaml"
    scene.write_text("body: {kind: box, size: [0.2, 0.05, 0.05], cells: [2, 1, 1]}\nlevels: 1\n"
                     "simulation:\n  fixed: [{box: {min: [-1, -1, -1], max: [1.0e-6, 1, 1]}}]\n"
                     "  integrator: {type: explicit, steps_per_frame: 4}\n  mode: finest\n  level: 1\n")
    proc = run(tet_adaptive_exe, "run", scene, "--duration", 0.05, "--no-progress")
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("tet-adaptive: warning: ")]
    assert warnings == ["tet-adaptive: warning: " + t for t in ineffective_settings(
        {"integrator": {"type": "explicit", "steps_per_frame": 4}, "mode": "finest", "level": 1})], proc.stderr
    assert len(warnings) == 2 and "simulated" in proc.stdout
    # before the run: ahead of the start-up line
    assert proc.stderr.index("steps_per_frame") < proc.stderr.index("start-up")
    # a tree file carries its scene's block: the same warnings; --mode level gives level its effect
    tree = tmp_path / "explicit.npz"
    assert run(tet_adaptive_exe, "build", scene, "--out", tree, "--no-progress").returncode == 0
    proc = run(tet_adaptive_exe, "run", tree, "--duration", 0.05, "--no-progress", "--mode", "level")
    assert proc.returncode == 0, proc.stderr
    assert "simulation.integrator.steps_per_frame: has no effect" in proc.stderr and "simulation.level" not in \
        proc.stderr, proc.stderr
