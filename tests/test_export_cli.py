"""`diffphy export` on a saved synthetic result: every format, and one-line errors for bad input."""
from __future__ import annotations

import mujoco
import numpy as np
import pygltflib as gl
import pytest
from test_export_synth import make_result

from diffphy_core import cli


@pytest.fixture(scope="module")
def result_file(tmp_path_factory):
    p = tmp_path_factory.mktemp("cli") / "result.npz"
    make_result(n_frames=9).save(p)
    return p


@pytest.mark.parametrize("fmt,name,extra", [
    ("bvh", "m.bvh", []), ("glb", "m.glb", []), ("mjcf", "m.xml", ["m_qpos.npz"]), ("npz", "m.npz", ["m_frames.csv"]),
])
def test_cli_writes_each_format(result_file, tmp_path, capsys, fmt, name, extra):
    rc = cli.main(["export", str(result_file), "--format", fmt, "--out", str(tmp_path / name)])
    assert rc == 0
    out = capsys.readouterr().out
    for f in [name] + extra:
        assert (tmp_path / f).is_file() and (tmp_path / f).stat().st_size > 0
        assert str(tmp_path / f) in out
    if fmt == "bvh":
        assert "Frames: 9" in (tmp_path / name).read_text()
    if fmt == "glb":
        assert len(gl.GLTF2().load(str(tmp_path / name)).animations) == 1
    if fmt == "mjcf":
        assert mujoco.MjModel.from_xml_path(str(tmp_path / name)).nq == 71


def test_cli_format_from_ending_and_fps(result_file, tmp_path):
    assert cli.main(["export", str(result_file), "--out", str(tmp_path / "a.npz"), "--fps", "15",
                     "--source", "kinematics"]) == 0
    z = np.load(tmp_path / "a.npz")
    assert float(z["fps"]) == 15.0 and len(z["times_s"]) == 5  # 8/30 s of video at 15 fps
    # a missing ending is added
    assert cli.main(["export", str(result_file), "--format", "glb", "--out", str(tmp_path / "b")]) == 0
    assert (tmp_path / "b.glb").is_file()


@pytest.mark.parametrize("argv_tail,needle", [
    (["--format", "bvh", "--out", "x.glb"], "--format bvh writes a '.bvh'"),
    (["--out", "x.fbx"], "cannot be told from the file ending"),
    (["--out", "x.bvh", "--fps", "0"], "frame rate"),
])
def test_cli_user_errors_are_one_line(result_file, tmp_path, capsys, argv_tail, needle):
    tail = [str(tmp_path / a) if a.startswith("x.") else a for a in argv_tail]
    assert cli.main(["export", str(result_file)] + tail) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_cli_bad_result_file(tmp_path, capsys):
    bad = tmp_path / "notes.npz"
    bad.write_text("not a zip")
    assert cli.main(["export", str(bad), "--out", str(tmp_path / "m.bvh")]) == 2
    err = capsys.readouterr().err
    assert "notes.npz" in err and "diffphy reconstruct" in err
