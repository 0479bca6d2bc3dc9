"""The ``opere-rl`` command: convert, ingest, topics; bad input gives one clear line."""

from __future__ import annotations

import bz2
import itertools
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from opere_rl import keys
from opere_rl.cli import main
from opere_rl.data import load_dataset
from opere_rl.io.mcap import write_mcap
from tests.streams import corridor_stream


def run_cli(*args: str, cwd=None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "opere_rl.cli", "-q", *args], capture_output=True, text=True, cwd=cwd, timeout=300
    )


@pytest.fixture(scope="module")
def carmen_log(radish, tmp_path_factory):
    """A real CARMEN excerpt: the first 2,000 lines of the Intel log, bzip2-compressed."""
    path = tmp_path_factory.mktemp("logs") / "intel-head.clf.bz2"
    with bz2.open(radish / "intel.clf.bz2", "rt") as source, bz2.open(path, "wt") as target:
        target.write("".join(itertools.islice(source, 2000)))
    return path


def test_convert_then_ingest_builds_a_dataset(carmen_log, tmp_path):
    mcap_path = tmp_path / "outputs" / "intel.mcap"  # a folder not made yet, as on a fresh checkout
    converted = run_cli("convert", str(carmen_log), str(mcap_path))
    assert converted.returncode == 0, converted.stderr
    assert mcap_path.exists()
    topics = run_cli("topics", str(mcap_path))
    assert topics.stdout.split() == [
        "/odom", "nav_msgs/msg/Odometry", "/scan", "sensor_msgs/msg/LaserScan", "/tf", "tf2_msgs/msg/TFMessage"
    ]
    out = tmp_path / "dataset"
    ingested = run_cli("ingest", str(mcap_path), str(carmen_log), "--out", str(out))
    assert ingested.returncode == 0, ingested.stderr
    data = load_dataset(out)[:]
    # Two logs of the same robot time: two episodes, the MCAP one and the CARMEN one, equal.
    assert data[keys.EPISODE].unique().tolist() == [0, 1]
    first, second = data[data[keys.EPISODE] == 0], data[data[keys.EPISODE] == 1]
    assert torch.equal(first[keys.MAP_IMAGE], second[keys.MAP_IMAGE])
    assert torch.equal(first[keys.MC_RETURN], second[keys.MC_RETURN])
    assert first[keys.MC_RETURN][0].item() == pytest.approx(first[keys.NEXT, keys.REWARD].sum().item(), rel=1e-5)
    assert "2 episodes" in ingested.stdout


def test_ingest_splits_at_gaps_and_reports_them(tmp_path):
    log = tmp_path / "gappy.mcap"
    write_mcap(log, corridor_stream(15.0, silent=(2.0, 9.5)))
    out = tmp_path / "dataset"
    assert main(["-q", "ingest", str(log), "--out", str(out)]) == 0
    data = load_dataset(out)[:]
    assert data[keys.EPISODE].unique().tolist() == [0, 1]
    assert main(["-q", "ingest", str(log), "--out", str(out), "--on-gap", "hold", "--overwrite"]) == 0
    assert load_dataset(out)[:][keys.EPISODE].unique().tolist() == [0]


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda d: d / "missing.mcap", "missing.mcap: no such file"),
        (lambda d: _write(d / "empty.mcap", b""), "empty.mcap"),
        (lambda d: _write(d / "foreign.mcap", b"\x89PNG\r\n\x1a\n" + bytes(200)), "foreign.mcap"),
        (lambda d: _truncated(d / "cut.mcap"), "cut.mcap"),
        (lambda d: _write(d / "bad.clf", b"FLASER 3 1.0 2.0 0 0 0 0 0 0 1.0 host 0.0\n"), "bad.clf: line 1"),
    ],
)
def test_bad_input_prints_one_line_naming_the_file_and_leaves_nothing(tmp_path, capsys, make, message):
    """In this process: ``main`` is what the console script runs (its exit status is ``main``'s return)."""
    log = make(tmp_path)
    out = tmp_path / "dataset"
    assert main(["-q", "ingest", str(log), "--out", str(out)]) == 2
    stderr = capsys.readouterr().err
    lines = stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("opere-rl: error: ") and message in lines[0], stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []


def test_missing_topic_error_lists_the_topics_present(tmp_path):
    log = tmp_path / "run.mcap"
    write_mcap(log, corridor_stream(2.0))
    result = run_cli("ingest", str(log), "--out", str(tmp_path / "d"), "--camera", "/camera/front")
    assert result.returncode == 2
    assert "/camera/front" in result.stderr and "/scan" in result.stderr and "/odom" in result.stderr


def test_recover_reads_the_readable_part_of_a_truncated_log(tmp_path):
    log = _truncated(tmp_path / "cut.mcap")
    out = tmp_path / "dataset"
    assert run_cli("ingest", str(log), "--out", str(out)).returncode == 2
    result = run_cli("ingest", str(log), "--out", str(out), "--recover")
    assert result.returncode == 0, result.stderr
    assert "recovered the readable part" in result.stdout
    data = load_dataset(out)[:]
    assert 0 < data.shape[0] < 40  # part of the 20 s (40 steps) the full log holds


def test_an_interrupted_ingest_leaves_nothing_behind(tmp_path):
    log = tmp_path / "long.mcap"
    write_mcap(log, corridor_stream(120.0))
    out = tmp_path / "dataset"
    process = subprocess.Popen(
        [sys.executable, "-m", "opere_rl.cli", "-q", "ingest", str(log), "--out", str(out)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        # as from a shell: a pytest-xdist worker ignores SIGINT, and a child Python inherits that and never sees Ctrl-C
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while not list(tmp_path.glob(".dataset.*.building")) and process.poll() is None and time.monotonic() < deadline:
        time.sleep(0.05)  # wait until the ingest is under way (imports can be slow on a fresh install)
    process.send_signal(signal.SIGINT)
    _, stderr = process.communicate(timeout=60)
    if process.returncode == 0:
        pytest.skip("the ingest finished before the interrupt")
    assert process.returncode == 1 and "interrupted" in stderr
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ["long.mcap"]


def _write(path, data: bytes):
    path.write_bytes(data)
    return path


def _truncated(path):
    write_mcap(path, corridor_stream(20.0), chunk_size=4096)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    return path


def test_console_script_is_installed_beside_the_interpreter():
    script = Path(sys.executable).parent / "opere-rl"
    result = subprocess.run([str(script), "--help"], capture_output=True, text=True)
    assert result.returncode == 0 and "convert" in result.stdout and "ingest" in result.stdout


def test_simulate_writes_one_log_per_episode_and_a_dataset_read_from_them(tmp_path):
    out = tmp_path / "sim"
    result = run_cli("simulate", "--world", "room", "--episodes", "2", "--max-steps", "6", "--seed", "3", "--out", str(out))
    assert result.returncode == 0, result.stderr
    assert sorted(p.name for p in (out / "logs").iterdir()) == ["episode_0000.mcap", "episode_0001.mcap"]
    data = load_dataset(out / "dataset")[:]
    assert data[keys.EPISODE].unique().tolist() == [0, 1]
    assert data.shape[0] == 12  # truncated after 6 steps each
    assert data[keys.NEXT, keys.TRUNCATED].sum().item() == 2
    probs = data[keys.BEHAVIOUR_ACTION_PROBS]
    torch.testing.assert_close(probs.sum(-1), torch.ones(12))
    assert (probs[data[keys.CANDIDATE_MASK].logical_not()] == 0).all()  # masked candidates never chosen
    torch.testing.assert_close(data[keys.ACTION_LOG_PROB], probs.gather(-1, data[keys.ACTION][:, None]).log().squeeze(-1))
    again = run_cli("simulate", "--world", "room", "--episodes", "2", "--max-steps", "6", "--seed", "3", "--out", str(out))
    assert again.returncode == 2 and "already exists" in again.stderr


def test_simulate_in_two_processes_writes_the_same_logs_and_dataset_as_one(tmp_path):
    common = ("simulate", "--world", "cave", "--episodes", "3", "--max-steps", "8", "--seed", "5")
    serial, parallel = tmp_path / "serial", tmp_path / "parallel"
    assert run_cli(*common, "--out", str(serial)).returncode == 0
    result = run_cli(*common, "--processes", "2", "--out", str(parallel))
    assert result.returncode == 0, result.stderr
    for name in ("episode_0000.mcap", "episode_0001.mcap", "episode_0002.mcap"):
        assert (parallel / "logs" / name).read_bytes() == (serial / "logs" / name).read_bytes()
    one, two = load_dataset(serial / "dataset")[:], load_dataset(parallel / "dataset")[:]
    assert one.shape == two.shape == (24,)
    assert (one == two).all()


@pytest.mark.parametrize(
    "args",
    [
        ("ingest", "x.mcap", "--out", "d", "--rate", "0"),
        ("ingest", "x.mcap", "--out", "d", "--max-gap", "-1"),
        ("ingest", "x.mcap", "--out", "d", "--gamma", "1.5"),
        ("simulate", "--episodes", "0", "--out", "d"),
        ("simulate", "--max-steps", "0", "--out", "d"),
        ("simulate", "--processes", "0", "--out", "d"),
    ],
)
def test_bad_arguments_are_usage_errors_not_tracebacks(tmp_path, monkeypatch, capsys, args):
    """In this process (argparse's usage error is the same code path the console script takes; the
    subprocess tests above and below cover the interpreter around it)."""
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exit_info:
        main(["-q", *args])
    assert exit_info.value.code == 2
    assert "error: argument" in capsys.readouterr().err.strip().splitlines()[-1]
    assert list(tmp_path.iterdir()) == []
