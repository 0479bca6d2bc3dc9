"""Convert + ingest a whole real CARMEN log, against the raw MCAP iteration rate.

Measures, in one run, on the same file:
- convert: CARMEN log → ROS 2 MCAP (``opere-rl convert``'s path);
- raw: iterating the converted MCAP's decoded sensor stream (the ceiling of
  any ingest), the mcap library's undecoded record iteration, and mcap_ros2's
  generic CDR decoder (what a plain ``iter_decoded_messages`` loop gets);
- ingest: the MCAP → mapping → trajectory → memmap dataset path (``opere-rl ingest``).

Prints and writes JSON: seconds and scans/s of each (medians over
``--repeat`` runs), ingest/raw ratio and the real-time factor of convert + ingest.

    python benchmarks/bench_ingest.py [--log ../shared/data/radish/intel.clf.bz2] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

from machine import describe_machine, write_json

DEFAULT_LOG = Path(__file__).resolve().parents[2] / "shared" / "data" / "radish" / "intel.clf.bz2"


def timed(function) -> tuple[float, object]:
    start = time.perf_counter()
    result = function()
    return time.perf_counter() - start, result


def run_once(log: Path, work: Path) -> dict:
    from mcap.reader import make_reader

    from opere_rl.data import build_dataset
    from opere_rl.io.carmen import CarmenStats
    from opere_rl.io.convert import carmen_to_mcap
    from opere_rl.io.logs import iter_log_episodes
    from opere_rl.io.mcap import iter_sensor_stream
    from opere_rl.messages import LaserScan
    from opere_rl.io.trajectories import ReadReport

    mcap_path = work / "log.mcap"
    stats = CarmenStats()
    convert_s, messages = timed(lambda: carmen_to_mcap(log, mcap_path, stats=stats))
    scans = stats.counts.get("FLASER", 0)
    robot_s = stats.last_stamp - stats.first_stamp

    raw_s, raw_scans = timed(lambda: sum(isinstance(m, LaserScan) for m in iter_sensor_stream(mcap_path)))

    def undecoded() -> int:
        with open(mcap_path, "rb") as file:
            return sum(1 for _ in make_reader(file).iter_messages())

    undecoded_s, undecoded_messages = timed(undecoded)

    def generic_decoder() -> int:
        from mcap_ros2.decoder import DecoderFactory

        with open(mcap_path, "rb") as file:
            reader = make_reader(file, decoder_factories=[DecoderFactory()])
            return sum(1 for _ in reader.iter_decoded_messages())

    generic_s, _ = timed(generic_decoder)
    report = ReadReport(str(mcap_path))
    dataset = work / "dataset"
    ingest_s, buffer = timed(lambda: build_dataset(iter_log_episodes(mcap_path, report=report), dataset))
    assert raw_scans == scans, (raw_scans, scans)
    return {
        "scans": scans,
        "messages": messages,
        "undecoded_messages": undecoded_messages,
        "robot_seconds": robot_s,
        "steps": len(buffer),
        "episodes": report.episodes,
        "convert_s": convert_s,
        "raw_iteration_s": raw_s,
        "undecoded_iteration_s": undecoded_s,
        "generic_decoder_iteration_s": generic_s,
        "ingest_s": ingest_s,
    }


def summarise(runs: list[dict]) -> dict:
    median = {key: statistics.median(run[key] for run in runs) for key in runs[0]}
    scans = median["scans"]
    total = median["convert_s"] + median["ingest_s"]
    return {
        **{key: median[key] for key in ("scans", "messages", "robot_seconds", "steps", "episodes")},
        "convert_s": median["convert_s"],
        "ingest_s": median["ingest_s"],
        "raw_iteration_s": median["raw_iteration_s"],
        "undecoded_iteration_s": median["undecoded_iteration_s"],
        "generic_decoder_iteration_s": median["generic_decoder_iteration_s"],
        "convert_scans_per_s": scans / median["convert_s"],
        "ingest_scans_per_s": scans / median["ingest_s"],
        "raw_scans_per_s": scans / median["raw_iteration_s"],
        "undecoded_messages_per_s": median["undecoded_messages"] / median["undecoded_iteration_s"],
        "ingest_over_raw": median["raw_iteration_s"] / median["ingest_s"],
        "ingest_over_generic_decoder": median["generic_decoder_iteration_s"] / median["ingest_s"],
        "convert_plus_ingest_s": total,
        "real_time_factor": median["robot_seconds"] / total,
        "targets": {"convert_plus_ingest_s": 60.0, "real_time_factor": 45.0, "ingest_over_raw": 0.30},
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--log", type=Path, default=DEFAULT_LOG, help="CARMEN log (default: the Intel log)")
    parser.add_argument("--repeat", type=int, default=1, help="runs; medians are reported")
    parser.add_argument("--out", type=Path, default=None, help="JSON output file")
    args = parser.parse_args(argv)
    if not args.log.exists():
        print(f"bench_ingest: {args.log} is absent (the shared real data); nothing measured", file=sys.stderr)
        return 2
    runs = []
    for _ in range(args.repeat):
        with tempfile.TemporaryDirectory() as work:
            runs.append(run_once(args.log, Path(work)))
    result = {"benchmark": "ingest", "log": str(args.log), "machine": describe_machine(), "repeat": args.repeat, **summarise(runs), "runs": runs}
    print(json.dumps(result, indent=2))
    write_json(result, args.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
