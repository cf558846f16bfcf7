"""The node's body: the default scene built on first use, cached by content, rebuilt on change."""

from pathlib import Path

import numpy as np
import pytest

from tet_adaptive_ros.bodies import DEFAULT_SCENE, resolve_body
from tet_adaptive_ros.errors import InputError
from tet_adaptive_ros.sim import Simulator, sim_config_from_dict

SCENES = Path(__file__).resolve().parents[1] / "config" / "scenes"


def test_default_body_is_built_once_then_loaded(tmp_path):
    lines = []
    first = resolve_body(cache=tmp_path, log=lines.append)
    assert first.built and first.source == DEFAULT_SCENE and first.tree_path.parent == tmp_path
    assert "building" in lines[0] and "built" in lines[-1] and " s " in lines[-1] + " "
    second = resolve_body(cache=tmp_path, log=lines.append)
    assert not second.built and "loaded cached tree" in lines[-1]
    assert second.tree.content_hash == first.tree.content_hash
    assert second.simulation == first.simulation
    sim = Simulator(second.tree, sim_config_from_dict(second.simulation))
    assert sim.handle_names == ["tip"]
    tip = sim.handle_vertices("tip")
    assert np.all(sim.model.rest_positions[tip, 0] >= 0.175 - 1e-12)  # the free end


def test_changed_scene_rebuilds_and_broken_cache_rebuilds(tmp_path):
    scene = tmp_path / "s.yaml"
    text = DEFAULT_SCENE.read_text()
    scene.write_text(text)
    a = resolve_body(scene_file=str(scene), cache=tmp_path / "c")
    scene.write_text(text.replace("youngs: 2.0e5", "youngs: 3.0e5"))
    b = resolve_body(scene_file=str(scene), cache=tmp_path / "c")
    assert b.built and b.tree_path != a.tree_path
    assert b.tree.youngs.max() == pytest.approx(3.0e5)
    b.tree_path.write_bytes(b"not a tree")
    lines = []
    c = resolve_body(scene_file=str(scene), cache=tmp_path / "c", log=lines.append)
    assert c.built and any("unreadable" in line for line in lines)


def test_tree_file_and_errors(tmp_path):
    body = resolve_body(cache=tmp_path)
    loaded = resolve_body(tree_file=str(body.tree_path))
    assert loaded.tree.content_hash == body.tree.content_hash and not loaded.built
    with pytest.raises(InputError, match="no such file"):
        resolve_body(tree_file=str(tmp_path / "missing.npz"))
    with pytest.raises(InputError, match="not a regular file"):
        resolve_body(scene_file=str(tmp_path))
    with pytest.raises(InputError, match="not both"):
        resolve_body(tree_file="a", scene_file="b")


def test_a_scene_given_as_tree_file_is_built_as_a_scene(tmp_path):
    """tree_file naming a scene YAML: built and cached as scene_file, and said so (the log read 'loaded tree file')."""
    scene = tmp_path / "s.yaml"
    scene.write_text(DEFAULT_SCENE.read_text())
    lines = []
    body = resolve_body(tree_file=str(scene), cache=tmp_path / "c", log=lines.append)
    assert body.source == scene and body.tree_path.parent == tmp_path / "c"
    assert "is a scene file" in lines[0] and not any("loaded tree file" in line for line in lines)
    again = resolve_body(tree_file=str(scene), cache=tmp_path / "c")
    assert not again.built and again.tree.content_hash == body.tree.content_hash


def test_a_mesh_the_scene_does_not_use_is_named_and_not_hashed(tmp_path):
    """A mesh given with a scene that has no ${mesh} (the default body): a warning, the cached body reused."""
    first = resolve_body(cache=tmp_path)
    mesh = tmp_path / "unused.obj"
    mesh.write_text("v 0 0 0\n")
    lines = []
    body = resolve_body(mesh=str(mesh), cache=tmp_path, log=lines.append)
    assert any(line.startswith("warning: mesh") and "not used" in line for line in lines), lines
    assert not body.built and body.tree_path == first.tree_path


def test_a_mesh_placeholder_with_a_default_still_takes_the_mesh(tmp_path):
    """``${mesh:-default}`` is a placeholder too: the given mesh is used (here: read, and refused as garbage)."""
    scene = tmp_path / "bunny.yaml"
    scene.write_text((SCENES / "bunny.yaml").read_text().replace("${mesh}", "${mesh:-missing.obj}"))
    mesh = tmp_path / "garbage.obj"
    mesh.write_text("not a mesh\n")
    lines = []
    with pytest.raises(InputError, match="garbage.obj"):
        resolve_body(scene_file=str(scene), mesh=str(mesh), cache=tmp_path / "c", log=lines.append)
    assert not any("not used" in line for line in lines), lines


def test_a_recording_given_as_tree_file_is_named_so(tmp_path):
    """``-p tree_file:=REC.mcap`` said 'corrupt or truncated: File is not a zip file'; info named it a recording."""
    from tet_adaptive_ros.errors import TreeFileError
    from tet_adaptive_ros.record.writer import SessionRecorder
    rec = tmp_path / "session.mcap"
    SessionRecorder(rec, fsync=False).close()
    with pytest.raises(TreeFileError) as err:
        resolve_body(tree_file=str(rec), cache=tmp_path / "c")
    assert str(err.value).startswith(f"{rec} is an MCAP recording, not a tree file: summarise it with "
                                     f"`tet-adaptive report {rec}`")


def test_a_scene_needing_a_mesh_names_the_node_parameter(tmp_path):
    """The bunny scene without a mesh said '(pass --mesh PATH)', the CLI's flag: the node takes ``-p mesh:=PATH``."""
    with pytest.raises(InputError) as err:
        resolve_body(scene_file=str(SCENES / "bunny.yaml"), cache=tmp_path / "c")
    assert str(err.value).endswith("needs a value for ${mesh} (set the node's mesh parameter: -p mesh:=PATH)")
    assert "--mesh" not in str(err.value)


def test_an_unused_mesh_goes_to_warn(tmp_path):
    """'mesh ... is not used' went to the node's INFO log with a 'warning:' text prefix: it goes to ``warn``."""
    mesh = tmp_path / "unused.obj"
    mesh.write_text("v 0 0 0\n")
    lines, warnings = [], []
    resolve_body(mesh=str(mesh), cache=tmp_path / "c", log=lines.append, warn=warnings.append)
    assert len(warnings) == 1 and warnings[0].startswith(f"mesh {mesh} is not used") and "warning" not in warnings[0]
    assert not any("not used" in line for line in lines), lines
