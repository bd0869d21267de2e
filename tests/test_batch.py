"""`opengs-fusion batch`: spec errors, local jobs against each scene alone, a broken scene, a killed job resumed,
Ray on a local instance, ScanNet labelled-mesh ground truth, and the report page in headless Chromium."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from opengs_fusion.batch import JobConfig, load_spec, parse_spec, run_batch, run_scene
from opengs_fusion.batch.spec import SpecError
from opengs_fusion.cli import main
from opengs_fusion.datasets.synthetic import SyntheticConfig, SyntheticSource, load_gt, write_synthetic

ROOMS = (0, 1, 2)
# figures compared between runs (a batch job and the same scene alone; a killed-and-resumed job and a whole one)
FIGURES = {"psnr": 0.05, "ssim": 0.002, "depth_l1_cm": 0.05, "fixed_miou": 0.5, "adaptive_miou": 0.5,
           "oracle_miou": 0.5, "fixed_macc": 0.5, "adaptive_macc": 0.5}
SPEC = """
[defaults]
format = "synthetic"
semantics = "oracle"
iters = 4
keyframe_every = 4
queries = ["floor", "sofa", "bed", "table"]
{scenes}
"""


def _spec_text(names: list[str], broken: bool = False) -> str:
    scenes = "".join(f'\n[[scene]]\nname = "{n}"\ndata = "rooms/{n}"\n' for n in names)
    if broken:
        scenes += '\n[[scene]]\nname = "broken"\ndata = "rooms/broken"\n'
    return SPEC.format(scenes=scenes)


@pytest.fixture(autouse=True)
def keep_thread_settings(monkeypatch: pytest.MonkeyPatch):  # type: ignore[no-untyped-def]
    """A job run in this process (run_scene, the local engine's in-process path) sets the thread limits of the
    process; put them back so that the rest of the suite runs as it would alone. (NUMBA_NUM_THREADS is left alone:
    numba refuses a value other than its launched pool's, and set_threads does not change it once numba is
    loaded.)"""
    import torch

    from opengs_fusion.batch.job import THREAD_ENV

    for key in (*THREAD_ENV, "OMP_WAIT_POLICY"):
        if key in os.environ:
            monkeypatch.setenv(key, os.environ[key])
        else:
            monkeypatch.delenv(key, raising=False)
    torch_threads = torch.get_num_threads()
    numba = sys.modules.get("numba")
    numba_threads = numba.get_num_threads() if numba is not None else None
    yield
    torch.set_num_threads(torch_threads)
    numba = sys.modules.get("numba")
    if numba is not None:
        numba.set_num_threads(numba_threads if numba_threads is not None else numba.config.NUMBA_NUM_THREADS)


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Three tiny synthetic rooms (16 frames, 96x72), a broken room folder (no meta.json) and spec.toml."""
    root = tmp_path_factory.mktemp("batch")
    for seed in ROOMS:
        write_synthetic(SyntheticSource(SyntheticConfig(seed=seed, num_frames=16, width=96, height=72)),
                        root / "rooms" / f"room{seed}")
    broken = root / "rooms" / "broken"
    (broken / "rgb").mkdir(parents=True)
    (broken / "poses.txt").write_text("not a pose\n")
    (root / "spec.toml").write_text(_spec_text([f"room{s}" for s in ROOMS], broken=True))
    return root


@pytest.fixture(scope="module")
def local_batch(workspace: Path) -> tuple[Path, int]:
    """``batch --engine local --jobs 2`` on the three rooms and the broken one: (out folder, exit status)."""
    out = workspace / "out_local"
    code = main(["batch", str(workspace / "spec.toml"), "--out", str(out), "--engine", "local", "--jobs", "2",
                 "--no-progress"])
    return out, code


def _rows(out: Path) -> dict[str, dict]:
    return {r["name"]: r for r in json.loads((out / "summary.json").read_text())["scenes"]}


def _assert_same_figures(a: dict, b: dict, what: str) -> None:
    for key, tol in FIGURES.items():
        assert (a.get(key) is None) == (b.get(key) is None), f"{what}: {key} present in one run only"
        if a.get(key) is not None:
            assert abs(a[key] - b[key]) <= tol, f"{what}: {key} {a[key]} vs {b[key]}"
    assert abs(a["gaussians"] - b["gaussians"]) <= max(5, 0.01 * a["gaussians"]), what
    assert a["keyframes"] == b["keyframes"] and a["frames"] == b["frames"], what


def test_spec_errors_name_the_field(tmp_path: Path) -> None:
    base = '[[scene]]\nname = "a"\ndata = "x"\nformat = "synthetic"\n'
    cases = [
        (base + "stride = 0\n", 'scene[0] "a".stride: must be an integer >= 1'),
        (base.replace('"synthetic"', '"kitti"'), 'scene[0] "a".format: must be one of'),
        (base + "colour = 1\n", 'scene[0] "a".colour: unknown field'),
        ('run = ["map", "render"]\n' + base, "unknown step 'render'"),
        ('[[scene]]\nname = "a"\nformat = "synthetic"\n', 'scene[0] "a".data: missing'),
        (base + base, "scene[1].name: 'a' is used twice"),
        ('[[scene]]\nname = "../up"\ndata = "x"\nformat = "tum"\n', "scene[0].name: must be 1-100 letters"),
        (base + 'resize = "12"\n', 'scene[0] "a".resize: must look like WIDTHxHEIGHT'),
        ("scene = 3\n", "at least one [[scene]] table"),
        ("[defaults]\nstrid = 2\n" + base, "defaults.strid: unknown field"),
        ('[scene]\nname = "a"\ndata = "x"\nformat = "synthetic"\n', "write each scene as [[scene]]"),
        ("[[scene\n", "not valid TOML"),
    ]
    for text, message in cases:
        with pytest.raises(SpecError, match=None) as e:
            parse_spec(text, tmp_path / "spec.toml")
        assert message in str(e.value) and "spec.toml" in str(e.value), (text, str(e.value))
    spec = parse_spec('run = ["metrics"]\n[defaults]\niters = 3\n' + base + 'queries = ["chair"]\n',
                      tmp_path / "spec.toml")
    scene = spec.scenes[0]
    assert scene.data == (tmp_path / "x").resolve() and scene.iters == 3 and scene.run == ("metrics",)
    assert scene.queries == ("chair",) and scene.semantics == "none"


def test_cli_reports_a_bad_spec_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    (tmp_path / "s.toml").write_text('[[scene]]\nname = "a"\ndata = "x"\nformat = "synthetic"\nstride = "2"\n')
    assert main(["batch", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and 'scene[0] "a".stride' in err[-1]
    (tmp_path / "s.toml").write_text('[[scene]]\nname = "a"\ndata = "x"\nformat = "synthetic"\n')
    assert main(["batch", str(tmp_path / "s.toml"), "--out", str(tmp_path / "o"), "--address", "auto"]) == 2
    assert "use it with --engine ray" in capsys.readouterr().err


@pytest.mark.slow
def test_local_jobs_match_each_scene_alone(workspace: Path, local_batch: tuple[Path, int], tmp_path: Path) -> None:
    """The batch table equals running each scene alone in this process (same figures within noise)."""
    out, _ = local_batch
    rows = _rows(out)
    spec = load_spec(workspace / "spec.toml")
    for scene in spec.scenes[: len(ROOMS)]:
        alone = run_scene(scene, tmp_path / "alone", JobConfig(threads=1))
        assert alone["status"] == "ok" and rows[scene.name]["status"] == "ok"
        _assert_same_figures(rows[scene.name], alone, scene.name)
        assert rows[scene.name]["psnr"] > 15 and rows[scene.name]["gaussians"] > 1000
        assert {"fixed_miou", "adaptive_miou", "oracle_miou"} <= set(rows[scene.name])
    for name in rows:
        if name != "broken":
            folder = out / "scenes" / name
            for f in ("map.ckpt", "mesh.ply", "trajectory.txt", "metrics.json", "thumbnail.png"):
                assert (folder / f).is_file(), (name, f)
            assert not (out / "scenes" / f"{name}.partial").exists()
    summary = json.loads((out / "summary.json").read_text())
    ok = [r["psnr"] for r in summary["scenes"] if r["status"] == "ok"]
    assert summary["mean"]["psnr"] == pytest.approx(np.mean(ok), abs=1e-3)
    csv = (out / "summary.csv").read_text().splitlines()
    assert csv[0].startswith("name,status,psnr") and csv[-1].startswith("mean,") and len(csv) == 2 + len(rows)


@pytest.mark.slow
def test_a_broken_scene_is_reported_and_the_others_finish(local_batch: tuple[Path, int]) -> None:
    out, code = local_batch
    rows = _rows(out)
    assert code == 1
    assert rows["broken"]["status"] == "failed" and "meta.json" in rows["broken"]["reason"]
    assert [rows[f"room{s}"]["status"] for s in ROOMS] == ["ok"] * len(ROOMS)
    error = json.loads((out / "scenes" / "broken.partial" / "error.json").read_text())
    assert error["reason"] == rows["broken"]["reason"]
    assert json.loads((out / "summary.json").read_text())["failed"][0]["name"] == "broken"


@pytest.mark.slow
def test_a_second_run_skips_complete_scenes(workspace: Path, local_batch: tuple[Path, int]) -> None:
    out, _ = local_batch
    spec = load_spec(workspace / "spec.toml")
    before = (out / "scenes" / "room0" / "map.ckpt").stat().st_mtime_ns
    res = run_batch(spec, out, jobs=2, progress=False)
    ok = [r for r in res.rows if r["status"] == "ok"]
    assert len(ok) == len(ROOMS) and all(r.get("skipped") for r in ok)
    assert (out / "scenes" / "room0" / "map.ckpt").stat().st_mtime_ns == before
    assert res.seconds < 60


def _wait_for_progress(folder: Path, frames: int, timeout: float) -> int:
    """The pid of the job once its progress file reports ``frames`` mapped and a checkpoint exists."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            prog = json.loads((folder / "progress.json").read_text())
        except (OSError, ValueError):
            prog = {}
        if prog.get("frames", 0) >= frames and (folder / "map.ckpt").is_file():
            return int(prog["pid"])
        time.sleep(0.1)
    raise AssertionError(f"no progress to {frames} frames in {folder} after {timeout} s")


def _kill_mid_run(workspace: Path, engine: str) -> dict:
    """Run room0 through ``batch --engine ENGINE`` in a subprocess, SIGKILL the job's worker process once 8 frames
    are mapped and a checkpoint is saved, and return the scene's row after the batch finished."""
    spec = workspace / f"spec_kill_{engine}.toml"
    spec.write_text(_spec_text(["room0"]))
    out = workspace / f"out_kill_{engine}"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(Path(__file__).resolve().parents[1]),
                                                        os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen([sys.executable, "-m", "opengs_fusion.cli", "batch", str(spec), "--out", str(out),
                             "--engine", engine, "--jobs", "1", "--checkpoint-every", "3", "--no-progress"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        pid = _wait_for_progress(out / "scenes" / "room0.partial", 8, timeout=300)
        os.kill(pid, signal.SIGKILL)
        stdout, _ = proc.communicate(timeout=600)
    finally:
        proc.kill()
    assert proc.returncode == 0, stdout
    return _rows(out)["room0"]


@pytest.mark.slow
def test_a_killed_job_is_retried_and_resumes_to_the_same_result(workspace: Path,
                                                                 local_batch: tuple[Path, int]) -> None:
    """SIGKILL the worker process mid-mapping: the pool is rebuilt, the scene resumes from its checkpoint (not from
    frame 0) and ends with the figures of the uninterrupted run."""
    row = _kill_mid_run(workspace, "local")
    assert row["status"] == "ok" and row["retries"] == 1 and row["resumed_after"] >= 6
    _assert_same_figures(row, _rows(local_batch[0])["room0"], "killed and resumed")


@pytest.mark.slow
def test_a_killed_ray_worker_is_retried_by_ray_and_resumes(workspace: Path, local_batch: tuple[Path, int]) -> None:
    """The same with the Ray engine: Ray's task retry runs the scene again on a new worker, which resumes from the
    checkpoint the killed one saved."""
    pytest.importorskip("ray", reason="ray is not installed (pip install 'opengs-fusion[ray]'; CI installs it)")
    row = _kill_mid_run(workspace, "ray")
    assert row["status"] == "ok" and row["resumed_after"] >= 6
    _assert_same_figures(row, _rows(local_batch[0])["room0"], "Ray worker killed and resumed")


@pytest.mark.slow
def test_ray_engine_on_a_local_instance(workspace: Path, local_batch: tuple[Path, int]) -> None:
    pytest.importorskip("ray", reason="ray is not installed (pip install 'opengs-fusion[ray]'; CI installs it)")
    spec = workspace / "spec_ray.toml"
    spec.write_text(_spec_text(["room0", "room1"], broken=True))
    out = workspace / "out_ray"
    code = main(["batch", str(spec), "--out", str(out), "--engine", "ray", "--jobs", "2", "--no-progress"])
    assert code == 1  # the broken scene
    rows, local = _rows(out), _rows(local_batch[0])
    assert rows["broken"]["status"] == "failed" and "meta.json" in rows["broken"]["reason"]
    for name in ("room0", "room1"):
        assert rows[name]["status"] == "ok"
        _assert_same_figures(rows[name], local[name], f"ray {name}")


@pytest.mark.slow
def test_scannet_labelled_mesh_scores_like_the_synthetic_ground_truth(workspace: Path,
                                                                      local_batch: tuple[Path, int]) -> None:
    """A labelled PLY in ScanNet's layout, built from a room's GT points with NYU40 ids, read through
    scannet_ground_truth, gives the protocol the same fixed-threshold scores as the room's own ground truth."""
    from opengs_fusion.commands.query import build_query_encoder
    from opengs_fusion.eval.protocol import LabelledPoints, score_methods
    from opengs_fusion.eval.scannet_labels import NYU40_CLASS_NAMES, scannet_ground_truth, write_labelled_mesh
    from opengs_fusion.io.checkpoint import load_checkpoint

    gt = load_gt(workspace / "rooms" / "room0")
    nyu = {n: i for i, n in enumerate(NYU40_CLASS_NAMES)}
    shared = [c for c, n in enumerate(gt.class_names) if n in nyu and c > 0]
    to_nyu = np.zeros(len(gt.class_names), np.int64)
    to_nyu[shared] = [nyu[gt.class_names[c]] for c in shared]
    scan = workspace / "scan"
    scan.mkdir()
    write_labelled_mesh(scan / "scene0000_00_vh_clean_2.labels.ply", gt.points.points, to_nyu[gt.points.class_ids],
                        faces=np.array([[0, 1, 2]]))
    names = list(NYU40_CLASS_NAMES)
    names[nyu["table"]] = "table"  # a configurable name list (same text here)
    scannet = scannet_ground_truth(scan, "nyu40", names)
    own = LabelledPoints(gt.points.points, np.where(np.isin(gt.points.class_ids, shared), gt.points.class_ids, 0),
                         gt.class_names)
    hmap = load_checkpoint(local_batch[0] / "scenes" / "room0" / "map.ckpt").hmap
    snap, enc = hmap.snapshot(), build_query_encoder({"kind": "oracle"})
    a = score_methods(snap, enc, scannet, ["fixed"])
    b = score_methods(snap, enc, own, ["fixed"])
    assert sorted(names[c] for c in a.classes) == sorted(gt.class_names[c] for c in b.classes) and a.classes
    assert a.scores["fixed"].miou == pytest.approx(b.scores["fixed"].miou, abs=1e-9)
    assert a.scores["fixed"].macc == pytest.approx(b.scores["fixed"].macc, abs=1e-9)
    # ScanNet20 drops the classes outside the benchmark (e.g. "lamp", NYU40 id 35) from the ground truth
    s20 = scannet_ground_truth(scan, "scannet20")
    assert 35 not in set(s20.class_ids.tolist()) and s20.methods() == ("fixed", "adaptive_offline")


def test_scannet_labels_reader_checks_its_input(tmp_path: Path) -> None:
    from opengs_fusion.eval.scannet_labels import read_labelled_mesh, scannet_ground_truth, write_labelled_mesh

    pts = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float64)
    path = write_labelled_mesh(tmp_path / "s_vh_clean_2.labels.ply", pts, np.array([1, 5, 35, 0]))
    p, lab = read_labelled_mesh(path)
    np.testing.assert_allclose(p, pts)
    assert lab.tolist() == [1, 5, 35, 0]
    assert scannet_ground_truth(tmp_path).class_ids.tolist() == [1, 5, 0, 0]  # lamp is not a ScanNet20 class
    with pytest.raises(ValueError, match="41 names"):
        scannet_ground_truth(path, "nyu40", ["wall", "floor"])
    with pytest.raises(ValueError, match="unknown label set"):
        scannet_ground_truth(path, "ade20k")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n"
                                       b"property float x\nend_header\n")
    with pytest.raises(ValueError, match="missing vertex properties y, z, label"):
        read_labelled_mesh(tmp_path / "bad.ply")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no \\*_vh_clean_2.labels.ply"):
        scannet_ground_truth(tmp_path / "empty")


@pytest.mark.slow
@pytest.mark.browser
def test_report_page_renders_in_chromium(local_batch: tuple[Path, int], browser) -> None:  # type: ignore[no-untyped-def]
    from browser_utils import chromium_available

    if not chromium_available():
        pytest.skip("no headless Chromium (/usr/bin/chromium) or playwright")
    out, _ = local_batch
    page = browser.new_page()
    page.goto((out / "report.html").as_uri())
    rows = page.locator("#scenes tbody tr")
    assert rows.count() == len(ROOMS) + 2  # three rooms, the broken one, the mean
    assert page.locator("#scenes tr.failed").count() == 1 and "meta.json" in page.locator("#failed").inner_text()
    assert page.locator("#figures svg").count() == 1 and page.locator("#curves svg").count() == 1
    assert page.locator("#figures svg path").count() > 10 and page.locator("#curves svg path").count() > 3
    widths = page.evaluate("() => Array.from(document.querySelectorAll('#thumbnails img')).map(i => i.naturalWidth)")
    assert widths == [320] * len(ROOMS)
    box = page.locator("#figures svg").bounding_box()
    assert box is not None and box["width"] > 300 and box["height"] > 150
    page.set_viewport_size({"width": 1200, "height": 1600})
    page.screenshot(path="/tmp/batch_report.png", full_page=True)
    page.close()


def test_job_plan_keeps_jobs_times_threads_within_the_cores() -> None:
    from opengs_fusion.batch.engines import plan_jobs

    assert (plan_jobs(4, cores=2).jobs, plan_jobs(4, cores=2).threads) == (2, 1)
    assert (plan_jobs(4, jobs=1, cores=2).jobs, plan_jobs(4, jobs=1, cores=2).threads) == (1, 2)
    assert (plan_jobs(1, cores=16).jobs, plan_jobs(1, cores=16).threads) == (1, 16)
    assert (plan_jobs(8, threads=4, cores=16).jobs, plan_jobs(8, threads=4, cores=16).threads) == (4, 4)
    assert (plan_jobs(3, cores=16).jobs, plan_jobs(3, cores=16).threads) == (3, 5)
    with pytest.raises(ValueError, match="--jobs must be >= 1"):
        plan_jobs(2, jobs=0)


def test_a_tracked_scene_is_mapped_and_scored_against_the_dataset_poses(tmp_path: Path) -> None:
    """A scene with ``poses = "track"`` runs the real tracker in its job: no frame lost on the first 20 frames of a
    300-frame room at 160x120, ATE and RPE in its row and the report's table, the tracked trajectory written."""
    from opengs_fusion.batch.report import table_html
    from opengs_fusion.datasets.base import SourceOptions

    write_synthetic(SyntheticSource(SyntheticConfig(seed=0, num_frames=300, width=160, height=120),
                                    SourceOptions(max_frames=20)), tmp_path / "room")
    (tmp_path / "spec.toml").write_text('[defaults]\nformat = "synthetic"\niters = 4\nkeyframe_every = 4\n'
                                        '[[scene]]\nname = "r"\ndata = "room"\nposes = "track"\n')
    row = run_scene(load_spec(tmp_path / "spec.toml").scenes[0], tmp_path / "out", JobConfig(threads=1))
    assert row["status"] == "ok" and row["poses"] == "track" and row["lost_frames"] == 0, row
    assert 0 < row["ate_rmse_cm"] < 2.0 and 0 < row["rpe_trans_cm"] < 2.0, row
    assert "ATE cm" in table_html([row])
    lines = (tmp_path / "out" / "scenes" / "r" / "trajectory.txt").read_text().split("\n")
    assert len([x for x in lines if x and not x.startswith("#")]) == 20


def test_ate_is_reported_when_tracking_ran(tmp_path: Path) -> None:
    """A scene mapped with ``poses = "track"`` gets ATE / RPE against the dataset's poses in its row and the
    report's table; with the dataset's poses there is no ATE. The trajectory here is the ground truth with a known
    error (+-1 cm along x on alternate frames), so the figures have an exact reference: the evaluation's."""
    from opengs_fusion.batch.job import ate_figures
    from opengs_fusion.batch.report import table_html
    from opengs_fusion.datasets.synthetic import SyntheticDirSource
    from opengs_fusion.mapping.mapper import Mapper, MapperConfig

    write_synthetic(SyntheticSource(SyntheticConfig(seed=0, num_frames=12, width=64, height=48)), tmp_path / "room")
    (tmp_path / "spec.toml").write_text('[[scene]]\nname = "r"\ndata = "room"\nformat = "synthetic"\n'
                                        'poses = "track"\n')
    scene = load_spec(tmp_path / "spec.toml").scenes[0]
    mapper = Mapper(MapperConfig.for_format("synthetic", poses="track"))
    for k, frame in enumerate(SyntheticDirSource(tmp_path / "room")):
        T = frame.T_wc.copy()
        T[0, 3] += 0.01 if k % 2 else -0.01
        mapper.trajectory.append((frame.timestamp, T))
    row = {"name": "r", "status": "ok", **ate_figures(scene, mapper)}
    assert row["ate_rmse_cm"] == pytest.approx(1.0, abs=0.05) and row["rpe_trans_cm"] == pytest.approx(2.0, abs=0.1)
    assert "ATE cm" in table_html([row])
    assert ate_figures(scene, Mapper(MapperConfig.for_format("synthetic", poses="dataset"))) == {}
