"""Stage outputs of the recipe (recipes/opere_mc_td_utils.save_atomic/load): round trip of every
allowed type, no code runs from a tampered file, clear errors naming the file, nothing half-written."""

from __future__ import annotations

import pickle
import subprocess
from collections import OrderedDict
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "recipes"))
import opere_mc_td_utils as U  # noqa: E402

from opere_rl.errors import OpereError  # noqa: E402
from opere_rl.modules import DualEncoderValueNet, MinEnsembleValue  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


class WritesMarker:
    """Unpickling this runs ``open(marker, "w")``: what a hostile stage output would do."""

    def __init__(self, marker: Path):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_round_trip_of_every_allowed_type(tmp_path: Path) -> None:
    observation = {"pixels": np.arange(12, dtype=np.uint8).reshape(3, 2, 2), "mask": np.array([True, False]),
                   "pose": np.array([0.5, -1.0, 3.0], dtype=np.float32), "index": np.arange(3)}
    obj = {
        "truth": torch.linspace(0, 1, 5, dtype=torch.float64), "episode": torch.tensor([0, 0, 1]),
        "points": [{"episode": 0, "step": 3, "expert": np.int64(2), "margin": np.float64(0.25), "logged": 1,
                    "observation": observation, "lookahead": {"map_image": np.zeros((2, 3, 4, 4), np.uint8)}}],
        "picks": [1, None, 0], "pair": (1.5, "a", True), 7: "int key", "empty": {},
    }
    U.save_atomic(obj, tmp_path / "stage.pt")
    back = U.load(tmp_path / "stage.pt")
    assert set(back) == set(obj) and back["picks"] == [1, None, 0] and back["pair"] == (1.5, "a", True) and back[7] == "int key"
    assert torch.equal(back["truth"], obj["truth"]) and back["truth"].dtype == torch.float64
    point = back["points"][0]
    assert type(point["expert"]) is np.int64 and point["expert"] == 2
    assert type(point["margin"]) is np.float64 and point["margin"] == 0.25
    for k, v in observation.items():
        assert isinstance(point["observation"][k], np.ndarray) and point["observation"][k].dtype == v.dtype
        np.testing.assert_array_equal(point["observation"][k], v)
    assert point["lookahead"]["map_image"].shape == (2, 3, 4, 4)
    assert [p.name for p in tmp_path.iterdir()] == ["stage.pt"]  # no temporary file left
    U.save_atomic({"a": [1, 2.5]}, tmp_path / "stage.json")
    assert U.load(tmp_path / "stage.json") == {"a": [1, 2.5]}


def test_a_state_dict_round_trips_and_loads_into_the_module(tmp_path: Path) -> None:
    """A checkpoint (the default value module's ``state_dict()``, an OrderedDict with module versions)."""
    torch.manual_seed(0)
    module = MinEnsembleValue(lambda: DualEncoderValueNet(hidden=8), num_members=2)
    U.save_atomic(module.state_dict(), tmp_path / "ours.pt")
    state = U.load(tmp_path / "ours.pt")
    assert type(state) is OrderedDict and state._metadata == module.state_dict()._metadata
    torch.manual_seed(1)
    other = MinEnsembleValue(lambda: DualEncoderValueNet(hidden=8), num_members=2)
    U.load_checkpoint(other, tmp_path / "ours.pt")
    assert all(torch.equal(a, b) for a, b in zip(other.state_dict().values(), module.state_dict().values()))


def test_a_checkpoint_of_another_model_is_an_error_naming_the_file(tmp_path: Path) -> None:
    """A folder written by another config (hidden 8, one member) resumed with this one (hidden 16, two)."""
    U.save_atomic(MinEnsembleValue(lambda: DualEncoderValueNet(hidden=8), num_members=1).state_dict(), tmp_path / "ours.pt")
    module = MinEnsembleValue(lambda: DualEncoderValueNet(hidden=16), num_members=2)
    before = {k: v.clone() for k, v in module.state_dict().items()}
    with pytest.raises(OpereError, match="ours.pt: a checkpoint of another model .*new output_dir"):
        U.load_checkpoint(module, tmp_path / "ours.pt")
    assert all(torch.equal(before[k], v) for k, v in module.state_dict().items())


@pytest.mark.parametrize("bad", [TensorDict({"a": torch.zeros(2)}, batch_size=[2]), {"m": torch.nn.Linear(2, 2)},
                                 {(1, 2): 3}, [np.array(["text"])], {U.NUMPY_TAG: 1}])
def test_types_outside_the_allowed_set_are_refused_at_save(tmp_path: Path, bad) -> None:
    with pytest.raises(TypeError):
        U.save_atomic(bad, tmp_path / "stage.pt")
    assert not any(tmp_path.iterdir())


def test_a_pickle_that_would_run_code_is_an_error_naming_the_file(tmp_path: Path) -> None:
    marker = tmp_path / "pwned"
    for name, write in (
        ("raw.pt", lambda path: path.write_bytes(pickle.dumps({"truth": WritesMarker(marker)}, protocol=2))),
        ("torch_saved.pt", lambda path: torch.save({"truth": torch.zeros(2), "x": WritesMarker(marker)}, path)),
    ):
        # The payload is live: unpickling it the unsafe way does create the marker.
        write(tmp_path / name)
        assert not marker.exists()
        with pytest.raises(OpereError) as error:
            U.load(tmp_path / name)
        assert str(tmp_path / name) in str(error.value) and "\n" not in str(error.value)
        assert not marker.exists()
    torch.load(tmp_path / "torch_saved.pt", weights_only=False)
    assert marker.exists()  # the control: the file would have run code


@pytest.mark.parametrize("content", [b"", b"not a zip", b"{\"a\": ", b"\xff\xfe"])
def test_damaged_files_are_an_error_naming_the_file(tmp_path: Path, content: bytes) -> None:
    for name in ("stage.pt", "stage.json"):
        (tmp_path / name).write_bytes(content)
        with pytest.raises(OpereError, match=str(tmp_path / name)):
            U.load(tmp_path / name)


def test_a_truncated_stage_output_is_an_error(tmp_path: Path) -> None:
    U.save_atomic({"values": torch.arange(10_000.0)}, tmp_path / "stage.pt")
    data = (tmp_path / "stage.pt").read_bytes()
    (tmp_path / "stage.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(OpereError, match="stage.pt"):
        U.load(tmp_path / "stage.pt")


def test_file_size_limit_is_an_opere_error_and_leaves_nothing(tmp_path: Path) -> None:
    """A disk that fills up (RLIMIT_FSIZE in a child process, SIGXFSZ ignored so the write fails with EFBIG)."""
    script = textwrap.dedent(f"""
        import resource, signal, sys, torch
        sys.path.insert(0, {str(ROOT / "recipes")!r})
        import opere_mc_td_utils as U
        from opere_rl.errors import OpereError
        from pathlib import Path
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
        try:
            U.save_atomic({{"values": torch.zeros(1_000_000)}}, Path({str(tmp_path / "stage.pt")!r}))
        except OpereError as error:
            print(error)
            sys.exit(2)
    """)
    result = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr[-2000:]
    assert "stage.pt" in result.stdout and "too large" in result.stdout.lower()
    assert not any(tmp_path.iterdir())
