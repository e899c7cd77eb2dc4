"""The paper's experiments as configuration plus one runner and a report."""

__all__ = ["Profile", "RunSpec", "load_profile", "read_results", "reproduce", "reproduce_shard",
           "run_jobs", "shard_status"]

from flowbelief.experiments.jobs import run_jobs
from flowbelief.experiments.profiles import Profile, RunSpec, load_profile
from flowbelief.experiments.reproduce import read_results, reproduce, reproduce_shard, shard_status
