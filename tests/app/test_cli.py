"""The ``torchconic`` command end to end: synth -> fit -> evaluate -> overlay, bad input, resume; frame
selections, left hands, smoothing, export, camera import and check, calibrate."""
import json
import os
import shutil

import cv2
import numpy as np
import pytest
import torch

from torchconic import HandModel, cpu_kernel
from torchconic.app import cli, tracking
from torchconic.app.poses import POSE_KEYS, read_records
from torchconic.cameras import Cameras, demo_cameras
from torchconic.app.progress import ProgressBar
from torchconic.app.tracking import PAPER_TRACKER

FRAMES = 8


def run(capsys, *argv):
    """``torchconic ARGV`` in-process: (exit status, stdout, stderr)."""
    status = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return status, out, err


def error_line(err):
    """The one error line, checking that there is exactly one and no traceback."""
    assert "Traceback" not in err
    errors = [line for line in err.splitlines() if line.startswith("torchconic: error: ")]
    assert len(errors) == 1, err
    return errors[0]


@pytest.fixture(scope="module")
def sequence(tmp_path_factory):
    root = tmp_path_factory.mktemp("cli")
    data = root / "data"
    assert cli.main(["synth", str(data), "--gesture", "spread", "--cameras", "3", "--frames", str(FRAMES),
                     "--size", "120x90", "--binary", "--seed", "1"]) == 0
    out = root / "fit"
    assert cli.main(["fit", str(data), "--out", str(out)]) == 0
    return data, out


@pytest.fixture
def data_copy(sequence, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(sequence[0], data)
    return data


def test_synth_writes_the_data_layout(sequence):
    data, _ = sequence
    assert sorted(os.listdir(data)) == ["cam0", "cam1", "cam2", "cameras.json", "ground_truth.jsonl", "synth.json"]
    assert sorted(os.listdir(data / "cam1")) == [f"{k:06d}.png" for k in range(FRAMES)]
    image = cv2.imread(str(data / "cam0" / "000003.png"), cv2.IMREAD_UNCHANGED)
    assert image.shape == (90, 120) and set(np.unique(image)) == {0, 255}
    with open(data / "cameras.json") as f:
        cameras = json.load(f)["cameras"]
    assert [c["name"] for c in cameras] == ["cam0", "cam1", "cam2"]
    assert set(cameras[0]) == {"name", "K", "R", "t", "width", "height"} and cameras[0]["width"] == 120
    truth = read_records(str(data / "ground_truth.jsonl"))[0]
    assert [list(r) for r in truth] == [["frame", "state", "joints"]] * FRAMES


def test_synth_noise_and_field_images(tmp_path, capsys):
    status, out, _ = run(capsys, "synth", tmp_path / "field", "--gesture", "wave", "--cameras", "2", "--frames",
                         "2", "--size", "40x30", "--noise", "0.05", "--seed", "4")
    assert status == 0 and "field images" in out
    image = cv2.imread(str(tmp_path / "field" / "cam0" / "000001.png"), cv2.IMREAD_UNCHANGED)
    assert len(np.unique(image)) > 20 and (image > 0).mean() > 0.5  # a noisy grey field
    common = ["--cameras", "1", "--frames", "1", "--size", "160x120", "--binary", "--seed", "2"]
    run(capsys, "synth", tmp_path / "clean", *common)
    run(capsys, "synth", tmp_path / "noisy", *common, "--noise", "0.25")
    clean, noisy = (cv2.imread(str(tmp_path / name / "cam0" / "000000.png"), cv2.IMREAD_UNCHANGED)
                    for name in ("clean", "noisy"))
    assert set(np.unique(noisy)) == {0, 255}
    assert 0.015 < (clean != noisy).mean() < 0.03  # Phi(-2) = 2.3% of the pixels flip
    status, _, err = run(capsys, "synth", tmp_path / "noisy", "--frames", "1")
    assert status == 2 and "already holds a synthetic sequence; use --overwrite" in error_line(err)
    assert np.array_equal(cv2.imread(str(tmp_path / "noisy" / "cam0" / "000000.png"), cv2.IMREAD_UNCHANGED), noisy)
    status, _, _ = run(capsys, "synth", tmp_path / "noisy", "--frames", "1", "--cameras", "1", "--size", "40x30",
                       "--overwrite")
    assert status == 0 and sorted(os.listdir(tmp_path / "noisy" / "cam0")) == ["000000.png"]
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    status, _, err = run(capsys, "synth", tmp_path / "mine", "--overwrite")
    assert status == 2 and "is not empty and holds no synthetic sequence" in error_line(err)


def test_fit_then_evaluate_recovers_the_joints(sequence, capsys):
    data, out = sequence
    records = read_records(str(out / "poses.jsonl"), POSE_KEYS)[0]
    assert len(records) == FRAMES and all(list(r)[:len(POSE_KEYS)] == list(POSE_KEYS) for r in records)
    status, text, _ = run(capsys, "evaluate", out, "--truth", data / "ground_truth.jsonl")
    assert status == 0
    with open(out / "evaluation.json") as f:
        result = json.load(f)
    assert result["mean_mm"] < 1.5 and result["max_mm"] < 6.0, (result["mean_mm"], result["max_mm"])
    assert len(result["frames"]) == FRAMES and "overall" in text and "mean joint error" in text
    assert cv2.imread(str(out / "evaluation.png")).shape == (360, 640, 3)
    status, again, _ = run(capsys, "evaluate", out)  # --truth defaults to the fitted data's
    assert status == 0 and again == text


def test_field_images_are_fitted_exactly_with_two_cameras(tmp_path, capsys):
    """The paper's purely simulated experiment: the model's own field images, 2 cameras."""
    data, out = tmp_path / "data", tmp_path / "fit"
    assert run(capsys, "synth", data, "--gesture", "pinch", "--cameras", "2", "--frames", "8", "--size", "120x90")[0] == 0
    status, _, err = run(capsys, "fit", data, "--out", out)
    assert status == 0 and "grey levels used as the field" in err and "saturation 1" in err
    run(capsys, "evaluate", out)
    with open(out / "evaluation.json") as f:
        result = json.load(f)
    assert result["mean_mm"] < 0.1 and result["max_mm"] < 0.5, (result["mean_mm"], result["max_mm"])


def test_fit_logs_progress_and_the_silhouette_method(sequence, tmp_path, capsys):
    status, out, err = run(capsys, "fit", sequence[0], "--out", tmp_path / "fit", "--iterations", "2")
    assert status == 0
    assert "torchconic: silhouettes of cam0: binary masks" in err
    assert f"fit {FRAMES}/{FRAMES} [" in err and "frames/s" in err
    assert out.startswith(f"tracked {FRAMES}/{FRAMES} frames") and "frames/s" in out and "poses.jsonl" in out
    # The first frame (no init.json) is found by the search: the steady rate is printed beside the whole loop's.
    with open(tmp_path / "fit" / "summary.json") as f:
        summary = json.load(f)
    assert summary["steady_frames"] < FRAMES and f"{summary['steady_frames']} fitted from one start at" in out


def test_interrupted_fit_resumes_to_the_same_poses(sequence, tmp_path, capsys, monkeypatch):
    data, full = sequence
    out = tmp_path / "fit"
    original = ProgressBar.__call__

    def interrupt_after_three(self, done, total):
        original(self, done, total)
        if done == 3:
            raise KeyboardInterrupt  # what Ctrl-C (SIGINT) does between frames

    monkeypatch.setattr(ProgressBar, "__call__", interrupt_after_three)
    status, _, err = run(capsys, "fit", data, "--out", out)
    assert status == 130 and "rerun with --resume" in err and "Traceback" not in err
    assert len(read_records(str(out / "poses.jsonl"), POSE_KEYS)[0]) == 3
    monkeypatch.setattr(ProgressBar, "__call__", original)
    status, text, err = run(capsys, "fit", data, "--out", out)
    assert status == 2 and "already holds this run (3 of 8 frames); use --resume" in error_line(err)
    status, text, err = run(capsys, "fit", data, "--out", out, "--resume")
    # The 3 frames were written from the refinement's first window (frames 0-7, emitted at once), so
    # the resume starts that window again (tests/app/test_tracking.py resumes after a window).
    assert status == 0 and "(8 new in" in text
    assert read_records(str(out / "poses.jsonl"), POSE_KEYS)[0] == read_records(str(full / "poses.jsonl"), POSE_KEYS)[0]
    # Without the refinement, the resume goes on after the frames written.
    status, _, _ = run(capsys, "fit", data, "--out", tmp_path / "plain", "--smoothness", "none")
    plain = read_records(str(tmp_path / "plain" / "poses.jsonl"), POSE_KEYS)[0]
    monkeypatch.setattr(ProgressBar, "__call__", interrupt_after_three)
    status, _, _ = run(capsys, "fit", data, "--out", out, "--smoothness", "none", "--overwrite")
    assert status == 130
    monkeypatch.setattr(ProgressBar, "__call__", original)
    status, text, err = run(capsys, "fit", data, "--out", out, "--smoothness", "none", "--resume")
    assert status == 0 and "resuming after 3 frames" in err and "(5 new in" in text
    assert read_records(str(out / "poses.jsonl"), POSE_KEYS)[0] == plain


def test_fit_refuses_a_different_run_unless_overwrite(sequence, tmp_path, capsys):
    data, full = sequence
    out = tmp_path / "fit"
    shutil.copytree(full, out)
    before = (out / "poses.jsonl").read_text()
    for extra in ([], ["--resume"]):
        status, _, err = run(capsys, "fit", data, "--out", out, "--iterations", "3", *extra)
        assert status == 2
        assert f"{out}: holds a different run (iterations 30 vs 3); use --overwrite" in error_line(err)
    assert (out / "poses.jsonl").read_text() == before  # nothing lost
    status, _, _ = run(capsys, "fit", data, "--out", out, "--iterations", "0", "--overwrite")
    assert status == 0 and (out / "poses.jsonl").read_text() != before


def _edit(path, change):
    with open(path) as f:
        spec = json.load(f)
    change(spec)
    with open(path, "w") as f:
        json.dump(spec, f)


BAD_INPUT = {
    "no cameras.json": (lambda d: os.remove(d / "cameras.json"), "{d}/cameras.json: no such file"),
    "malformed cameras.json": (lambda d: (d / "cameras.json").write_text('{"cameras": [}'),
                               "{d}/cameras.json: invalid JSON"),
    "missing field": (lambda d: _edit(d / "cameras.json", lambda c: c["cameras"][2].pop("t")),
                      "{d}/cameras.json: cameras[2].t: missing"),
    "bad field": (lambda d: _edit(d / "cameras.json", lambda c: c["cameras"][0].update(K=[[1, 0], [0, 1]])),
                  "{d}/cameras.json: cameras[0].K: expected 3x3 numbers"),
    "camera folder missing": (lambda d: shutil.rmtree(d / "cam1"),
                              "{d}/cam1: camera folder missing (cameras.json lists camera 'cam1')"),
    "different frame names": (lambda d: os.rename(d / "cam2" / "000005.png", d / "cam2" / "frame5.png"),
                              "{d}/cam2: frame files differ from {d}/cam0: missing 000005.png; extra frame5.png"),
    "corrupt image": (lambda d: (d / "cam1" / "000000.png").write_bytes(b"\x89PNG\r\n\x1a\nbroken"),
                      "{d}/cam1/000000.png: cannot decode image (corrupt or not an image)"),
    "empty image file": (lambda d: (d / "cam0" / "000000.png").write_bytes(b""),
                         "{d}/cam0/000000.png: cannot decode image (corrupt or not an image)"),
    "wrong image size": (lambda d: cv2.imwrite(str(d / "cam2" / "000000.png"), np.zeros((60, 80), np.uint8)),
                         "{d}/cam2/000000.png: image is 80x60 but cameras.json gives camera 'cam2' 120x90"),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_gives_one_line_and_status_2(case, data_copy, tmp_path, capsys):
    break_it, message = BAD_INPUT[case]
    break_it(data_copy)
    status, out, err = run(capsys, "fit", data_copy, "--out", tmp_path / "out")
    assert status == 2
    assert error_line(err).startswith("torchconic: error: " + message.format(d=data_copy))
    assert not (tmp_path / "out" / "poses.jsonl").exists() or not (tmp_path / "out" / "poses.jsonl").read_text()


def test_a_bad_image_mid_run_keeps_the_frames_before_it(data_copy, tmp_path, capsys):
    (data_copy / "cam0" / "000002.png").write_bytes(b"not a png")
    status, _, err = run(capsys, "fit", data_copy, "--out", tmp_path / "out", "--iterations", "1")
    line = error_line(err)
    assert status == 2 and f"{data_copy}/cam0/000002.png: cannot decode image" in line
    assert "the 2 frames before it are kept in" in line and "--resume" in line
    assert len(read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0]) == 2


def test_empty_silhouette_is_not_tracked_and_the_run_goes_on(data_copy, tmp_path, capsys):
    for frame in range(4, FRAMES):
        for cam in ("cam0", "cam1", "cam2"):
            os.remove(data_copy / cam / f"{frame:06d}.png")
    cv2.imwrite(str(data_copy / "cam0" / "000001.png"), np.zeros((90, 120), np.uint8))
    status, out, err = run(capsys, "fit", data_copy, "--out", tmp_path / "out")
    assert status == 0
    assert f"{data_copy}/cam0/000001.png: empty silhouette; frame 000001 not tracked" in err
    assert "tracked 3/4 frames" in out and "not tracked: 000001" in out
    records = read_records(str(tmp_path / "out" / "poses.jsonl"), POSE_KEYS)[0]
    assert [r["tracked"] for r in records] == [True, False, True, True]
    assert records[1]["state"] == records[0]["state"]


def test_other_bad_options(sequence, tmp_path, capsys):
    data, out = sequence
    for argv, message in [
        (["fit", tmp_path / "nowhere", "--out", tmp_path / "o"], f"{tmp_path}/nowhere: no such data folder"),
        (["fit", data, "--out", tmp_path / "o", "--hand", tmp_path / "hand.json"], "hand.json: no such file"),
        (["fit", data, "--out", tmp_path / "o", "--resume", "--overwrite"], "--resume and --overwrite exclude"),
        (["fit", data, "--out", tmp_path / "o", "--saturation", "2"], "saturation must be in (0, 1]"),
        (["evaluate", out, "--truth", tmp_path / "none.jsonl"], "none.jsonl: no such file"),
        (["overlay", data, tmp_path / "empty"], "poses.jsonl: no such file"),
        (["overlay", data, out, "--fps", "0"], "--fps must be positive"),
        (["fit", data, "--out", tmp_path / "o", "--iterations", "-1"], "iterations must be >= 0"),
        (["synth", tmp_path / "s", "--noise", "-1"], "noise must be >= 0"),
        (["render", tmp_path / "r", "--tau", "-1"], "tau must be >= 0"),
    ] + ([] if torch.cuda.is_available() else [
        (["fit", data, "--out", tmp_path / "o", "--device", "cuda"], "--device cuda: CUDA is not available")]):
        status, _, err = run(capsys, *argv)
        assert status == 2 and message in error_line(err), (argv, err)


def test_overlay_writes_pngs_and_mp4s(sequence, capsys):
    data, out = sequence
    status, text, _ = run(capsys, "overlay", data, out, "--fps", "12")
    assert status == 0 and "wrote 24 PNGs and 3 MP4s" in text
    assert sorted(os.listdir(out / "overlay")) == ["cam0", "cam0.mp4", "cam1", "cam1.mp4", "cam2", "cam2.mp4"]
    assert cv2.imread(str(out / "overlay" / "cam2" / "000007.png")).shape == (270, 720, 3)
    video = cv2.VideoCapture(str(out / "overlay" / "cam0.mp4"))
    assert int(video.get(cv2.CAP_PROP_FRAME_COUNT)) == FRAMES
    video.release()


def test_demo_runs_the_whole_job(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(cli, "cmd_synth", None)  # the demo calls synthesize itself, not the synth command
    argv = ["demo", tmp_path / "demo", "--frames", "3", "--size", "80x60"]
    status, text, _ = run(capsys, *argv)
    assert status == 0 and "demo done: mean 3D joint error" in text
    for path in ("data/cameras.json", "data/ground_truth.jsonl", "fit/poses.jsonl", "fit/evaluation.png",
                 "fit/overlay/cam0.mp4", "fit/overlay/cam2/000002.png"):
        assert (tmp_path / "demo" / path).exists(), path
    assert run(capsys, *argv)[0] == 0  # a second demo replaces the first


def test_render_still_works(tmp_path, capsys):
    status, text, _ = run(capsys, "render", tmp_path / "r", "--cameras", "2", "--size", "40x30")
    assert status == 0 and sorted(os.listdir(tmp_path / "r")) == ["cam0.png", "cam1.png", "cameras.json"]



HUGE = 10 ** 400  # a JSON integer too big for a double (math.isfinite overflows on it)
NOT_FINITE = pytest.mark.parametrize("number", [HUGE, float("nan"), float("inf")],
                                    ids=["400 digits", "NaN", "Infinity"])


def _change_line(path, index, change):
    lines = path.read_text().splitlines()
    record = json.loads(lines[index])
    change(record)
    lines[index] = json.dumps(record)  # NaN and Infinity as Python writes them
    path.write_text("\n".join(lines) + "\n")


@NOT_FINITE
@pytest.mark.parametrize("which", ["poses", "truth"])
def test_evaluate_refuses_numbers_that_are_not_finite_doubles(sequence, tmp_path, capsys, which, number):
    data, fit = sequence
    out, truth = tmp_path / "fit", tmp_path / "truth.jsonl"
    shutil.copytree(fit, out)
    shutil.copy(data / "ground_truth.jsonl", truth)
    path = out / "poses.jsonl" if which == "poses" else truth
    _change_line(path, 2, lambda record: record["joints"][4].__setitem__(1, number))
    status, _, err = run(capsys, "evaluate", out, "--truth", truth)
    assert status == 2 and error_line(err).startswith(f"torchconic: error: {path}: line 3: joints: expected ")


@NOT_FINITE
def test_fit_refuses_an_init_json_with_numbers_that_are_not_finite_doubles(data_copy, tmp_path, capsys, number):
    (data_copy / "init.json").write_text(json.dumps({"root_position": [0, number, 0]}))
    status, _, err = run(capsys, "fit", data_copy, "--out", tmp_path / "out")
    assert status == 2
    assert error_line(err).startswith(f"torchconic: error: {data_copy / 'init.json'}: root_position: expected ")


@pytest.mark.parametrize("bug", [ValueError, RuntimeError, KeyError])
def test_an_internal_bug_keeps_its_traceback(sequence, tmp_path, capsys, monkeypatch, bug):
    def broken(*args, **kwargs):
        raise bug("an internal bug")

    threads = torch.get_num_threads()
    for name, argv in [("SilhouetteRenderer", ["render", tmp_path / "r"]),
                       ("track_folder", ["fit", sequence[0], tmp_path / "fit", "--threads", "2"])]:
        monkeypatch.setattr(cli, name, broken)
        with pytest.raises(bug, match="an internal bug"):
            cli.main([str(a) for a in argv])
        assert "torchconic: error" not in capsys.readouterr().err
        assert not cli.log.handlers and torch.get_num_threads() == threads  # main still restores the process
        assert cpu_kernel.threads_setting() is None


@pytest.mark.parametrize("argv,idle,expected", [([], 2, 2), ([], 1, 1), (["--kernel-threads", "3"], 2, 3)])
def test_fit_gives_the_kernel_the_idle_cores_or_kernel_threads(sequence, tmp_path, monkeypatch, argv, idle, expected):
    """fit's C kernel runs on --kernel-threads threads, by default the idle cores (idle_threads, at most
    KERNEL_THREADS), while torch keeps --threads; both are restored when main returns."""
    seen = []

    def spy(*args, **kwargs):
        seen.append((cpu_kernel.get_threads(), torch.get_num_threads()))
        raise cli.CommandError("seen")  # stops the command here, as bad input would

    monkeypatch.setattr(cli, "track_folder", spy)
    monkeypatch.setattr(tracking, "idle_threads", lambda limit: min(idle, limit))
    threads = torch.get_num_threads()
    assert cli.main([str(a) for a in ["fit", sequence[0], tmp_path / "fit", *argv]]) == 2
    assert seen == [(expected, 1)]
    assert cpu_kernel.threads_setting() is None and torch.get_num_threads() == threads
    with pytest.raises(SystemExit):
        cli.main(["fit", str(sequence[0]), str(tmp_path / "bad"), "--kernel-threads", "0"])


def test_ctrl_c_prints_one_line(sequence, tmp_path, capsys, monkeypatch):
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt  # what Ctrl-C (SIGINT) does

    monkeypatch.setattr(cli, "track_folder", interrupted)
    status, out, err = run(capsys, "fit", sequence[0], "--out", tmp_path / "fit")
    poses = tmp_path / "fit" / "poses.jsonl"
    assert status == 130 and out == ""
    assert err == f"torchconic: interrupted; the frames done are in {poses}, rerun with --resume to continue\n"
    status, out, err = run(capsys, "demo", tmp_path / "demo", "--frames", "1", "--cameras", "1", "--size", "40x30")
    assert status == 130 and "2/4 tracking it" in out and err == "torchconic: interrupted\n"  # a demo has no --resume
    monkeypatch.setattr(cli, "synthesize", interrupted)
    status, out, err = run(capsys, "synth", tmp_path / "synth")
    assert status == 130 and out == "" and err == "torchconic: interrupted\n"


OUTPUT_COMMANDS = [["render"], ["synth"], ["fit", "DATA"], ["overlay", "DATA"], ["evaluate"], ["demo"]]


@pytest.mark.parametrize("command", OUTPUT_COMMANDS, ids=lambda argv: argv[0])
def test_every_command_takes_its_output_folder_as_out_or_as_option(command, capsys):
    parser = cli.build_parser()
    for given in (["OUT"], ["--out", "OUT"], ["OUT", "--out", "OUT"], ["--out", "OUT", "OUT/"]):
        args = parser.parse_args(command + given)
        assert args.out in ("OUT", "OUT/") and getattr(args, "data", "DATA") == "DATA", given
    for given, message in [([], "the following arguments are required: OUT (or --out OUT)"),
                           (["A", "--out", "B"], "give the output folder once: OUT A and --out B differ")]:
        with pytest.raises(SystemExit) as exit:
            parser.parse_args(command + given)
        err = capsys.readouterr().err
        assert exit.value.code == 2 and f"torchconic {command[0]}: error: {message}" in err, err


def test_options_may_come_between_data_and_out():
    args = cli.build_parser().parse_args(["fit", "DATA", "--iterations", "3", "OUT", "--resume"])
    assert (args.data, args.out, args.iterations, args.resume) == ("DATA", "OUT", 3, True)


def test_fit_data_out_is_fit_data_dash_dash_out(sequence, tmp_path, capsys):
    data, fit = sequence
    status, text, _ = run(capsys, "fit", data, tmp_path / "fit")
    assert status == 0 and f"poses: {tmp_path / 'fit' / 'poses.jsonl'}" in text
    assert (tmp_path / "fit" / "poses.jsonl").read_text() == (fit / "poses.jsonl").read_text()
    status, text, _ = run(capsys, "evaluate", "--out", tmp_path / "fit")
    assert status == 0 and (tmp_path / "fit" / "evaluation.json").exists()
    status, _, _ = run(capsys, "render", "--out", tmp_path / "r", "--cameras", "1", "--size", "40x30")
    assert status == 0 and sorted(os.listdir(tmp_path / "r")) == ["cam0.png", "cameras.json"]


# ------------------------------------------------------------- issue 14: frames, left hands, new commands

def test_fit_start_stop_step_tracks_only_those_frames(sequence, tmp_path, capsys):
    data, full = sequence
    out = tmp_path / "part"
    status, text, _ = run(capsys, "fit", data, out, "--start", "2", "--stop", "7", "--step", "2", "--iterations", "2")
    assert status == 0 and text.startswith("tracked 3/3 frames")
    records = read_records(str(out / "poses.jsonl"), POSE_KEYS)[0]
    assert [r["frame"] for r in records] == ["000002", "000004", "000006"]
    with open(out / "run.json") as f:
        assert json.load(f)["frames"] == [2, 7, 2]
    status, _, err = run(capsys, "fit", data, out, "--start", "3", "--stop", "7", "--step", "2", "--iterations", "2",
                         "--resume")
    assert status == 2 and "holds a different run (frames [2, 7, 2] vs [3, 7, 2]); use --overwrite" in error_line(err)
    status, _, err = run(capsys, "fit", data, out, "--iterations", "2", "--resume")  # no selection: another run too
    assert status == 2 and "frames [2, 7, 2] vs None" in error_line(err)
    status, text, _ = run(capsys, "fit", data, out, "--start", "2", "--stop", "7", "--step", "2", "--iterations", "2",
                          "--resume")
    assert status == 0 and "nothing new to fit" in text
    # The defaults spelt out select what no option does: the full run resumes with them.
    shutil.copytree(full, tmp_path / "all")
    status, text, _ = run(capsys, "fit", data, tmp_path / "all", "--start", "0", "--step", "1", "--resume")
    assert status == 0 and "nothing new to fit" in text


@pytest.mark.parametrize("argv, message", [
    (["--step", "0"], "--step must be >= 1, got 0"),
    (["--start", "-1"], "--start must be >= 0, got -1"),
    (["--stop", "-2"], "--stop must be >= 0, got -2"),
    (["--start", "8"], "frames 8:None:None select none of the 8 frames"),
    (["--start", "5", "--stop", "5"], "frames 5:5:None select none of the 8 frames"),
])
def test_fit_frame_selection_errors_are_one_line(sequence, tmp_path, capsys, argv, message):
    status, _, err = run(capsys, "fit", sequence[0], tmp_path / "out", *argv)
    assert status == 2 and message in error_line(err)
    assert not (tmp_path / "out" / "poses.jsonl").exists()


def test_hand_left_and_right_are_the_built_in_hands(tmp_path, capsys):
    data, out = tmp_path / "data", tmp_path / "fit"
    status, _, _ = run(capsys, "synth", data, "--hand", "left", "--cameras", "3", "--frames", "2", "--size", "120x90",
                       "--binary", "--gesture", "spread", "--seed", "2")  # 2 frames: rest, then the spread hand
    assert status == 0
    left_file = HandModel.default_file("left")
    with open(data / "synth.json") as f:
        assert json.load(f)["hand"] == os.path.abspath(left_file)
    status, _, err = run(capsys, "fit", data, out, "--hand", "left")
    assert status == 0, err
    with open(out / "run.json") as f:
        assert json.load(f)["hand"] == os.path.abspath(left_file)
    run(capsys, "evaluate", out)
    with open(out / "evaluation.json") as f:
        result = json.load(f)
    assert result["mean_mm"] < 3.0, result["mean_mm"]  # the left hand fits its own silhouettes
    status, _, err = run(capsys, "fit", data, out, "--hand", "right", "--resume")  # another hand: another run
    assert status == 2 and "holds a different run (hand" in error_line(err)
    status, text, _ = run(capsys, "overlay", data, out)  # the fit's hand from run.json: the left one
    assert status == 0 and "wrote 6 PNGs" in text
    args = cli.build_parser().parse_args(["fit", "D", "O", "--hand", "right"])
    assert args.hand is None  # right: the built-in hand, recorded in run.json as no file
    assert cli.build_parser().parse_args(["fit", "D", "O", "--hand", "./left"]).hand == "./left"


def test_fit_smooth_writes_smoothed_poses_beside_the_raw_ones(sequence, tmp_path, capsys):
    out = tmp_path / "fit"
    status, text, _ = run(capsys, "fit", sequence[0], out, "--iterations", "2", "--smooth", "savgol")
    smoothed = out / "poses_smoothed.savgol.jsonl"
    assert status == 0 and f"smoothed poses (savgol): {smoothed}" in text
    raw = read_records(str(out / "poses.jsonl"), POSE_KEYS)[0]
    assert [r["frame"] for r in read_records(str(smoothed), POSE_KEYS)[0]] == [r["frame"] for r in raw]
    with pytest.raises(SystemExit) as exit:
        cli.main(["fit", str(sequence[0]), str(out), "--smooth", "median"])
    assert exit.value.code == 2 and "invalid choice: 'median'" in capsys.readouterr().err


def test_export_writes_the_files_it_names(sequence, tmp_path, capsys):
    _, fit = sequence
    out = tmp_path / "fit"
    shutil.copytree(fit, out)
    before = (out / "poses.jsonl").read_text()
    status, text, _ = run(capsys, "export", out, "--format", "csv")
    assert status == 0 and str(out / "export" / "poses.csv") in text and (out / "export" / "poses.csv").exists()
    target = tmp_path / "anim" / "hand.bvh"
    status, text, _ = run(capsys, "export", "--out", out, "--format", "bvh", "--smooth", "one-euro", "--to", target)
    assert status == 0 and text.strip().endswith(str(target)) and "smoothed by one-euro" in text
    assert target.read_text().startswith("HIERARCHY")
    assert (out / "poses.jsonl").read_text() == before  # the export never changes the raw poses
    for argv, message in [(["export", tmp_path / "nothing", "--format", "npz"], "poses.jsonl: no such file"),
                          (["export", out, "--format", "npz", "--fps", "0"], "--fps must be positive")]:
        status, _, err = run(capsys, *argv)
        assert status == 2 and message in error_line(err), argv


def _opencv_camera_file(path, cameras, c):
    """Camera ``c`` of ``cameras`` as an OpenCV FileStorage YAML file (camera_matrix, R, T, image size)."""
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    storage.write("camera_matrix", cameras.K[c].numpy())
    storage.write("R", cameras.R[c].numpy())
    storage.write("T", cameras.t[c].numpy().reshape(3, 1))
    storage.write("image_width", cameras.width)
    storage.write("image_height", cameras.height)
    storage.release()


def test_cameras_import_writes_a_camera_file_and_refuses_to_overwrite(tmp_path, capsys):
    cameras = demo_cameras(2, (90, 120))
    paths = [tmp_path / f"{name}.yml" for name in cameras.names]
    for c, path in enumerate(paths):
        _opencv_camera_file(path, cameras, c)
    target = tmp_path / "data" / "cameras.json"
    status, text, _ = run(capsys, "cameras", "import", "opencv", *paths, "--out", target)
    assert status == 0 and "wrote 2 cameras (120x90: cam0, cam1) from opencv" in text and str(target) in text
    back = Cameras.load(target)
    assert back.names == cameras.names and back.image_size == (90, 120)
    for a, b in ((back.K, cameras.K), (back.R, cameras.R), (back.t, cameras.t)):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-12)  # FileStorage writes doubles exactly enough
    status, _, err = run(capsys, "cameras", "import", "opencv", *paths, "--out", target)
    assert status == 2 and f"--out {target}: exists; use --overwrite to replace it" in error_line(err)
    assert run(capsys, "cameras", "import", "opencv", *paths, "--out", target, "--overwrite")[0] == 0
    for argv, message in [(["opencv", *paths, "--out", tmp_path], "is a folder; give the camera file to write"),
                          (["blender", *paths, "--out", tmp_path / "c.json"], "unknown calibration format 'blender'"),
                          (["opencv", tmp_path / "none.yml", "--out", tmp_path / "c.json"], "none.yml")]:
        status, _, err = run(capsys, "cameras", "import", *argv)
        assert status == 2 and message in error_line(err), argv
    with pytest.raises(SystemExit):  # --out names the file and is required
        cli.build_parser().parse_args(["cameras", "import", "opencv", "a.yml"])
    capsys.readouterr()


def test_cameras_check_draws_one_image_per_camera(sequence, tmp_path, capsys):
    data = tmp_path / "data"
    shutil.copytree(sequence[0], data)
    status, text, _ = run(capsys, "cameras", "check", data)
    names = [str(data / "camera_check" / f"cam{c}.png") for c in range(3)]
    assert status == 0 and text.strip() == f"wrote 3 camera check images: {', '.join(names)}"
    assert all(cv2.imread(name) is not None for name in names)
    status, _, _ = run(capsys, "cameras", "check", data, "--out", tmp_path / "check")
    assert status == 0 and sorted(os.listdir(tmp_path / "check")) == ["cam0.png", "cam1.png", "cam2.png"]
    status, _, err = run(capsys, "cameras", "check", tmp_path / "nowhere")
    assert status == 2 and "nowhere: no such data folder" in error_line(err)


def test_calibrate_passes_its_options_and_prints_the_message(sequence, tmp_path, capsys, monkeypatch):
    from torchconic.app import calibrate

    status, _, err = run(capsys, "calibrate", sequence[0], tmp_path / "hand.json", "--frames", "2")
    assert status == 2 and "need at least 3" in error_line(err)  # the real function's one-line refusal
    calls = []

    def calibrated(data, out, base_hand_file=None, frames=None, progress=None):
        calls.append((data, out, base_hand_file, frames))
        progress(1, 1)
        return {"message": "calibrated on 3 frames", "hand": out}

    monkeypatch.setattr(calibrate, "calibrate_folder", calibrated)
    status, text, _ = run(capsys, "calibrate", sequence[0], "--out", tmp_path / "hand.json", "--hand", "left",
                          "--frames", "000001,000003,000005")
    assert status == 0 and text == "calibrated on 3 frames\n"
    assert calls == [(str(sequence[0]), str(tmp_path / "hand.json"), HandModel.default_file("left"),
                      "000001,000003,000005")]


def _fit_two_frames(capsys, data, out, *options) -> dict:
    """``torchconic fit`` of 2 frames with 2 iterations and ``options``: its run.json options."""
    status, text, _ = run(capsys, "fit", data, out, *options, "--stop", "2", "--iterations", "2")
    assert status == 0 and text.startswith("tracked 2/2 frames")
    with open(out / "run.json") as f:
        return json.load(f)["options"]


def _default_resume_refused(capsys, data, out) -> str:
    """The one-line error of resuming the run in ``out`` with the default options."""
    status, _, err = run(capsys, "fit", data, out, "--stop", "2", "--iterations", "2", "--resume")
    assert status == 2
    return error_line(err)


def _recorded_and_refused(capsys, data, out, option, text, key, value):
    """``fit DATA OUT option text`` (a flag without ``text``: None): run.json records ``key`` as
    ``value``, and resuming the run with the default options is refused naming ``key value vs`` the
    default (another run)."""
    assert _fit_two_frames(capsys, data, out, option, *([] if text is None else [text]))[key] == value
    assert f"{key} {value!r} vs {getattr(tracking.TrackOptions, key)!r}" in _default_resume_refused(capsys, data, out)


def _bad_values_refused(capsys, data, tmp_path, option, values, expected):
    """``fit DATA BAD option value`` for each of ``values``: argparse's exit 2 with ``option: expected``,
    and nothing written."""
    for bad in values:
        with pytest.raises(SystemExit) as exit:
            cli.main(["fit", str(data), str(tmp_path / "bad"), option, bad])
        err = capsys.readouterr().err
        assert exit.value.code == 2 and f"{option}: {expected}" in err, err
        assert not (tmp_path / "bad").exists()


def test_fit_velocity_gain_is_recorded_and_checked(sequence, tmp_path, capsys):
    data, _ = sequence
    _recorded_and_refused(capsys, data, tmp_path / "gain", "--velocity-gain", "0.75", "velocity_gain", 0.75)
    _bad_values_refused(capsys, data, tmp_path, "--velocity-gain", ("-1", "nan", "fast"),
                        "expected a finite number >= 0")


def test_fit_unseen_gain_is_recorded_and_checked(sequence, tmp_path, capsys):
    data, _ = sequence
    out = tmp_path / "unseen"
    _recorded_and_refused(capsys, data, out, "--unseen-gain", "0.5", "unseen_gain", 0.5)
    records = [json.loads(line) for line in (out / "poses.jsonl").read_text().splitlines()]
    assert all(len(r["seen"]) == 26 for r in records)  # what --resume predicts the next frame with
    before = tmp_path / "before"  # 1: the tracker of before, which computes and records no shares
    assert _fit_two_frames(capsys, data, before, "--unseen-gain", "1")["unseen_gain"] == 1.0
    assert all("seen" not in json.loads(line) for line in (before / "poses.jsonl").read_text().splitlines())
    _bad_values_refused(capsys, data, tmp_path, "--unseen-gain", ("-0.1", "1.5", "nan", "half"),
                        "expected a number in [0, 1]")


@pytest.mark.parametrize("option, key, other, other_value, also, also_value, bad, expected", [
    ("--release", "release", "0.03", 0.03, "None", None, ("0", "1", "nan", "-0.5", "some"),
     "expected 'none' or a number in (0, 1)"),  # default none
    ("--reseed", "reseed", "none", None, "0.1", 0.1, ("0", "1", "nan", "-0.5", "some"),
     "expected 'none' or a number in (0, 1)"),  # default 0.03
    ("--polish", "polish", "2", 2.0, "None", None, ("-1", "inf", "nan", "some"),
     "expected 'none' or a finite number >= 0 (mm)"),  # default 5 (mm)
    ("--smoothness", "smoothness", "none", None, "30", 30.0, ("0", "-1", "inf", "nan", "some"),
     "expected 'none' or a finite number > 0"),  # default 100
    ("--retrack", "retrack", "none", None, "2.5", 2.5, ("0", "-1", "inf", "nan", "some"),
     "expected 'none' or a finite number > 0 (mm)"),  # default 4 (mm)
])
def test_fit_numbers_or_none_are_recorded_and_checked(sequence, tmp_path, capsys, option, key, other, other_value,
                                                      also, also_value, bad, expected):
    """--release and --reseed (shares in (0, 1)), --polish (a margin in mm), --smoothness (a weight
    > 0) and --retrack (a distance in mm > 0), one parser's ways: a
    value other than the default is recorded and another run than the default's; "none" in any
    case, or a number in range, is taken; anything else refused."""
    data, _ = sequence
    _recorded_and_refused(capsys, data, tmp_path / key, option, other, key, other_value)
    assert _fit_two_frames(capsys, data, tmp_path / "also", option, also)[key] == also_value
    _bad_values_refused(capsys, data, tmp_path, option, bad, expected)


@pytest.mark.parametrize("flag,key", [("--no-arm-refit", "arm_refit"), ("--count-undecided", "ignore_undecided")])
def test_fit_flag_turning_a_default_off_is_recorded(sequence, tmp_path, capsys, flag, key):
    """--no-arm-refit, --count-undecided: run.json records arm_refit / ignore_undecided False, another
    run than the default's; without the flag the default (True) is recorded."""
    data, _ = sequence
    _recorded_and_refused(capsys, data, tmp_path / "off", flag, None, key, False)
    assert _fit_two_frames(capsys, data, tmp_path / "on")[key] is True


def test_fit_tracker_paper_records_the_papers_options(sequence, tmp_path, capsys):
    data, _ = sequence
    out = tmp_path / "paper"
    options = _fit_two_frames(capsys, data, out, "--tracker", "paper")
    assert {k: options[k] for k in PAPER_TRACKER} == PAPER_TRACKER and options["smoothness"] is None
    # --smoothness given: the paper's tracker takes it too.
    assert _fit_two_frames(capsys, data, tmp_path / "paper30", "--tracker", "paper", "--smoothness", "30")[
        "smoothness"] == 30.0
    assert "recovery False vs True" in _default_resume_refused(capsys, data, out)  # the robust default is another run
