"""The leaderboard on real cluster backends (issue 16): a dask.distributed scheduler and workers
started on localhost, and a local Ray instance, each giving the same rows as loky (compute times
aside), with a user's path from the caller's folder. Needs the `dist` extra."""

from __future__ import annotations

import dataclasses

import pytest

from cspr_gym.commands.leaderboard import LeaderboardConfig, aggregate, run_leaderboard

MYPATHS = (
    "from cspr_gym.references import HelixCurve, TimedPath\n"
    "def helix():\n"
    "    return TimedPath(HelixCurve((0.0, 0.2), 0.2, -0.6, -0.8, 1.0), 1.5, 0.3, 0.3, name='my-helix')\n"
)
CONFIG = LeaderboardConfig(
    controllers=("pid-antiwindup", "feedforward"),
    families=(),
    references=("random-7001", "mypaths_cluster:helix"),
    scenarios=("nominal", "realistic"),
    seeds=(0, 1),
    jobs=2,
)


def _comparable(config: LeaderboardConfig) -> list[dict]:
    rows = aggregate(run_leaderboard(config).results)
    assert rows and all(r["failed"] == 0 for r in rows), [r["error"] for r in rows]
    return [{k: v for k, v in r.items() if not k.startswith(("compute_time", "error"))} for r in rows]


@pytest.fixture(scope="module")
def user_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("cluster")
    (folder / "mypaths_cluster.py").write_text(MYPATHS)
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(folder)
        yield folder


@pytest.fixture(scope="module")
def loky_rows(user_folder):
    """The rows of the local loky backend, once for both clusters."""
    rows = _comparable(CONFIG)
    assert {r["family"] for r in rows} == {"held-out", "user"}
    return rows


@pytest.mark.slow
def test_dask_distributed_cluster_gives_the_rows_of_loky(user_folder, loky_rows) -> None:
    distributed = pytest.importorskip("distributed")
    with (
        distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster,
        distributed.Client(cluster),
    ):
        assert _comparable(dataclasses.replace(CONFIG, backend="dask")) == loky_rows


@pytest.mark.slow
def test_local_ray_instance_gives_the_rows_of_loky(user_folder, loky_rows) -> None:
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, object_store_memory=100 * 2**20, log_to_driver=False)
    try:
        assert _comparable(dataclasses.replace(CONFIG, backend="ray", jobs=-1)) == loky_rows
    finally:
        ray.shutdown()
