"""The experiments: ``reproduce`` (the paper's tables and figures) and ``benchmark``
(the field's standard benchmarks)."""

from __future__ import annotations

__all__ = ["benchmark", "reproduce"]

import time
from pathlib import Path

import click
from click.core import ParameterSource

from flowbelief.cli.common import (
    SEED,
    FlowbeliefCLIError,
    Integer,
    fail_cleanly,
    hdf5_writer,
    locking,
    threads_option,
)
from flowbelief.limits import MAX_DRAWS
from flowbelief.locks import exclusive


@click.group()
def benchmark() -> None:
    """Standard benchmarks of the field, with their own data and protocol."""


@benchmark.command(name="eth-ucy")
@click.argument("root", type=click.Path(exists=True, file_okay=False, path_type=Path))
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="where the data, runs, metrics.json and report.md go (rerun to resume)")
@click.option("--scenes", metavar="A,B,...",
              help="the scenes to run [every one ROOT has: eth, hotel, univ, zara1, zara2]")
@click.option("--iterations", type=click.IntRange(min=1),
              help="the flow's training steps [the trajectory-best preset's: 4000]")
@click.option("--seed", type=SEED, default=0, show_default=True)
@click.option("--samples", type=Integer(20, MAX_DRAWS), default=100, show_default=True,
              help="samples per case for the sampled metrics (a flow samples its 24 "
                   "dimensions one at a time: cost grows with this)")
@click.option("--quiet", "-q", is_flag=True, help="no progress bar")
@fail_cleanly
@hdf5_writer
@locking("out")
def benchmark_eth_ucy(root: Path, out: Path, scenes: str | None, iterations: int | None,
                      seed: int, samples: int, quiet: bool) -> None:
    """The ETH/UCY pedestrian protocol on the release in ROOT (ROOT/SCENE/{train,val,test}/
    *.txt): 8 observed steps, 12 predicted, leave one scene out; trains the flow, cv and
    cv-kalman per scene and writes OUT/report.md and OUT/metrics.json."""
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.experiments.eth_ucy import run_benchmark
    from flowbelief.runs.settings import split_names

    run_benchmark(root, out, scenes=split_names(scenes, "--scenes") if scenes else None,
                  iterations=iterations, seed=seed, samples=samples, echo=click.echo,
                  progress=not quiet)


def _echo_status(profile: str, out: Path) -> None:
    """Print ``reproduce --status``: one line per (run, seed) item, then a summary naming
    the shards (of one item each) still to run."""
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.experiments import read_results, shard_status
    from flowbelief.experiments.report import format_duration

    rows = shard_status(profile, out)
    width = max(len(r["run"]) for r in rows)
    for r in rows:
        state = r["state"]
        if state == "training":
            state += f" (iteration {r['iteration']:,} of {r['iterations']:,}"
            if "it_per_s" in r:
                state += f", {r['it_per_s']:.2f} it/s"
            if "training_left_s" in r:
                state += f", about {format_duration(r['training_left_s'])} left"
            state += ")"
        elif state == "not started" and "training_left_s" in r:
            state += (f" (about {format_duration(r['training_left_s'])} of training, as "
                      "its trained seeds took)")
        if "log_likelihood_std" in r:
            state += f" {r['log_likelihood_std']:.3f}"
            if "log_likelihood_std_se" in r:
                state += f" ± {r['log_likelihood_std_se']:.3f}"
        if "kl_t13_mean" in r:
            state += f", KL at 13 s {r['kl_t13_mean']:.3f}"
        if "gap" in r:
            gap = r["gap"]
            side = "below" if gap["nats"] >= 0 else "above"
            state += (f", {abs(gap['nats']):.3f} ± {gap['se']:.3f} nats {side} "
                      f"{gap['against']} (paired)")
        if r.get("train_time_s") is not None:
            took = f"{r['train_time_s'] / 60:.1f} min"
            state = (f"trained in {took}, not scored yet" if state == "trained" else
                     f"{state}, trained in {took}")
        if r.get("other_settings"):
            state += ("; scored with evaluation settings other than the profile's: its "
                      "shard (or collecting) scores it again")
        if "process" in r:
            state += f", being written by process {r['process']}"
        click.echo(f"{r['item']:>3}  {r['run']:<{width}}  seed {r['seed']}  {state}")
    to_train = [r for r in rows if r["state"] in ("training", "not started")]
    if to_train:
        known = [r["training_left_s"] for r in to_train if "training_left_s" in r]
        unknown = len(to_train) - len(known)
        click.echo(f"training left: about {format_duration(sum(known))} of one process at "
                   f"the speeds measured so far, over {len(known)} items" +
                   (f"; {unknown} more not estimated (no seed of their run has trained yet)"
                    if unknown else "") + "; scoring not included")
    left = [r["item"] for r in rows if r["state"] != "scored" or r.get("other_settings")]
    counts = {s: sum(r["state"] == s for r in rows)
              for s in ("scored", "trained", "training", "not started")}
    rescore = sum(bool(r.get("other_settings")) for r in rows)
    done = [f"{n} {s}" for s, n in counts.items()]
    if rescore:
        done[0] += f" ({rescore} with other evaluation settings)"
    click.echo(f"{out}: " + ", ".join(done) + f" of {len(rows)}" +
               (f"; to run: --shard I/{len(rows)} for I in {_ranges(left)}" if left else
                "; every run is done: run reproduce without --shard to collect them"))
    if (out / "metrics.json").exists():
        files = read_results(out)["manifest"]  # refuses a report or figure not as listed
        click.echo(f"collected: {out / 'report.md'} and {len(files) - 1} figures match "
                   "the manifest in metrics.json")


def _ranges(numbers: list[int]) -> str:
    """Sorted ``[1, 2, 3, 7, 9, 10]`` as ``1-3, 7, 9-10``."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and runs[-1][1] == n - 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


@click.command()
@click.option("--quick", "profile", flag_value="quick", default=True,
              help="reduced settings, about 6 minutes on 2 CPU cores (default)")
@click.option("--full", "profile", flag_value="full",
              help="the paper's settings (100,000 trajectories, 3,000 / 10,000 iterations, "
                   "batch 2,048, 3 seeds; the presets at 40,000): about 22 hours of one CPU "
                   "core; see --jobs and --shard")
@click.option("--profile", "profile", help="another profile: 'tiny' (seconds, for tests) or a "
              "TOML file")
@click.option("--out", "-o", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="output directory [default: results/PROFILE]")
@click.option("--force", is_flag=True, help="redo everything instead of reusing finished runs")
@click.option("--shard", metavar="I/N",
              help="train and score only every N-th run (one run per seed), from the I-th, "
                   "into --out, without figures or report; after all N shards, the same "
                   "command without --shard collects them (reusing every finished run)")
@click.option("--status", is_flag=True,
              help="only show where each run (one per seed, numbered as --shard counts them) "
                   "stands in --out: scored (its score and paired gap), trained, training "
                   "(iteration, speed, time left) or not started; changes nothing")
@click.option("--jobs", "-j", type=click.IntRange(min=1), default=1, show_default=True,
              help="train and score this many runs at once, each in its own process (a "
                   "--shard of one run; logs in --out/logs), then collect them; each gets "
                   "--threads threads [default: the cores divided among the jobs]")
@click.option("--quiet", "-q", is_flag=True, help="no progress bars")
@threads_option
@fail_cleanly
@hdf5_writer
def reproduce(profile: str, out: Path | None, force: bool, shard: str | None, status: bool,
              jobs: int, quiet: bool) -> None:
    """Reproduce the paper's tables and figures from nothing: simulate, train every model,
    score all on held-out data, draw the figures, write DIR/report.md and DIR/metrics.json.

    Re-running skips finished steps; an interrupted run continues where it stopped."""
    # here, not at the top: the library imports torch; --help must not
    from flowbelief.experiments import reproduce as run_reproduce
    from flowbelief.experiments import reproduce_shard

    out = out or Path("results") / Path(profile).stem
    if status:
        if force or shard is not None or jobs > 1:
            raise FlowbeliefCLIError("--status only reads: it takes no --force, --shard or "
                                     "--jobs")
        _echo_status(profile, out)
        return
    if shard is not None and jobs > 1:
        raise FlowbeliefCLIError("--shard and --jobs exclude each other (--jobs runs the "
                                 "shards itself, one run each)")
    if shard is not None:
        if force:
            raise FlowbeliefCLIError("--shard and --force exclude each other (a shard never "
                                     "deletes the runs of the others)")
        done = reproduce_shard(profile, out, shard, progress=not quiet)
        click.echo(f"shard {done['shard']}: {len(done['runs'])} runs in {out / 'runs'} "
                   f"({done['elapsed_s']:.0f} s); when every shard is done, run the same "
                   "command without --shard to collect them")
        if done["busy"]:
            click.echo(f"skipped {len(done['busy'])} runs that another process is writing "
                       f"(a shard started twice?): {', '.join(done['busy'])}; this shard is "
                       "complete only when that process has finished them")
        return
    ran = None  # with --jobs: how its shard processes ran, for the report
    with exclusive(out):  # shards share --out by design; a whole reproduce does not
        if jobs > 1:
            ran = _run_jobs(profile, out, jobs, force)
            force = False  # cleared by _run_jobs; the collect reuses what the jobs made
        metrics = run_reproduce(profile, out, force=force, progress=not quiet, jobs=ran)
    click.echo(f"wrote {out / 'report.md'} and {out / 'metrics.json'} "
               f"({metrics['elapsed_s']:.0f} s)")


def _run_jobs(profile: str, out: Path, jobs: int, force: bool) -> dict:
    """``reproduce --jobs N``: every shard in its own process, N at a time (after clearing
    ``out`` with ``force``); how they ran, for the report."""
    # here, not at the top: the library imports torch; --help must not
    import torch

    from flowbelief.experiments.jobs import run_jobs, threads_per_job
    from flowbelief.experiments.reproduce import clear_outputs

    if force:
        clear_outputs(out)
    given = click.get_current_context().get_parameter_source("threads")
    threads = torch.get_num_threads() if given == ParameterSource.COMMANDLINE \
        else threads_per_job(jobs)
    start = time.perf_counter()
    shards = run_jobs(profile, out, jobs, threads=threads)
    return {"jobs": jobs, "threads": threads, "shards": shards,
            "elapsed_s": round(time.perf_counter() - start, 1)}
