"""The evaluate table: every row of every kind of result, as the command prints it."""

from flowbelief.evaluation.render import evaluation_lines

BASE = {"data": "b.h5 [test split]", "model": "flow", "conditioner": "gru", "task": "history",
        "n": 27, "log_likelihood_is_bound": False, "log_likelihood_std": -0.86759,
        "log_likelihood_std_se": 0.09712, "log_likelihood": -6.57031,
        "log_likelihood_se": 0.09712, "coverage": {"0.68": 0.8889, "0.95": 1.0}}

SAMPLED = {"energy_score": 6.19612, "energy_score_se": 0.42468, "rmse_mean": 9.838,
           "rmse_mode": 9.61942, "min_ade_20": 3.22758, "min_fde_20": 3.22758,
           "sharpness_units": "target units^2", "sharpness_hpd95": 1027.4,
           "sharpness_hpd95_se": 33.1}


def test_the_rows_are_aligned_and_name_the_conditioner_of_a_learned_model():
    lines = evaluation_lines({**BASE, **SAMPLED, "short_trajectories": 13,
                              "trajectories": 30}, learned=True)
    assert lines == [
        "data                                              b.h5 [test split]",
        "model                                             flow / gru on the history task",
        "targets scored                                    27",
        "log-likelihood, standardized                      -0.8676 +- 0.0971",
        "log-likelihood, physical (nats)                   -6.5703 +- 0.0971",
        "trajectories too short for the task (skipped)     13 of 30",
        "HPD coverage at 0.68 (nominal)                    0.889",
        "HPD coverage at 0.95 (nominal)                    1.000",
        "energy score (lower is better)                    6.1961 +- 0.4247",
        "RMSE of the mean / of the most likely sample      9.8380 / 9.6194",
        "minADE / minFDE, best of 20                       3.2276 / 3.2276",
        "sharpness: mean 0.95 HPD volume (target units^2)  1027 +- 33",
    ]


def test_a_classical_model_a_bound_and_the_paired_difference():
    against = {"run": "r_kf", "model": "cv-kalman", "log_likelihood": -4.1,
               "difference": -0.25, "difference_se": 0.031, "n": 40}
    lines = evaluation_lines({**BASE, "model": "ukf", "log_likelihood_is_bound": True,
                              "against": against}, learned=False)
    assert lines[1].split(None, 1)[1] == "ukf on the history task"
    assert lines[3].startswith("log-likelihood, standardized (a lower bound)  ")
    assert lines[-2:] == [
        "against r_kf (cv-kalman), its log-likelihood (nats)  -4.1000",
        "paired difference, this minus that (nats)            -0.2500 +- 0.0310 (SE "
        "clustered by trajectory, 40 pairs)"]


def test_the_temporal_tasks_kl_rows():
    kl = {"kl_t13_mean": 0.5, "kl_t13_std": 0.01, "kl_noise_floor_mean": 0.02,
          "kl_noise_floor_std": 0.003, "log_likelihood_t13": -7.0,
          "log_likelihood_t13_se": 0.2}
    lines = evaluation_lines({**BASE, **kl, "task": "temporal"}, learned=True)
    assert [line.split("  ")[0] for line in lines[-3:]] == [
        "KL at t = 13 s (mean +- std over draws)", "KL noise floor (data vs data)",
        "log-likelihood at t = 13 s, physical"]
    assert lines[-3].endswith("  0.5000 +- 0.0100")


def test_the_trajectory_tasks_rows_and_table_by_step():
    trajectory = {"steps": 3, "log_likelihood_per_step": -2.19, "ade_1": 1.5, "fde_1": 2.5,
                  "ade_1_mode": 1.6, "fde_1_mode": 2.6, "kde_nll": 3.1, "kde_nll_se": 0.1,
                  "final_coverage": {"0.95": 0.9},
                  "by_step": [{"step": 1, "displacement_mean": 0.5,
                               "min_displacement_20": 0.25, "kde_nll": 1.0}],
                  "nonfinite_samples": 0.0125}
    lines = evaluation_lines({**BASE, **SAMPLED, **trajectory}, learned=True)
    assert lines[11].startswith("non-finite samples (replaced by finite draws of their belief)")
    assert lines[11].endswith("  1.25%")
    assert lines[12].startswith("log-likelihood per step (3 steps, nats)")
    assert lines[16].startswith("final position's HPD coverage at 0.95 (KDE)")
    assert lines[-4:] == ["", "by step ahead:",
                          " step  mean path error  best of 20  KDE NLL",
                          "    1            0.500       0.250    1.000"]


def test_the_table_by_horizon_with_and_without_samples():
    rows = [{"ahead_s": 2.5, "n": 27, "log_likelihood": -6.5703, "log_likelihood_se": 0.0971,
             "n_sampled": 27, "coverage_0.95": 1.0, "energy_score": 6.19612,
             "rmse_mean": 9.838, "min_fde_20": 3.22758},
            {"ahead_s": 5.0, "n": 3, "log_likelihood": -9.0, "log_likelihood_se": 1.5,
             "n_sampled": 0}]
    lines = evaluation_lines({**BASE, "by_horizon": rows}, learned=True)
    assert lines[-5:] == [
        "", "by time ahead of the last observation (s):",
        "     ahead   pairs      log-lik. (nats) cov. 0.95   energy     RMSE minFDE20",
        "       2.5      27     -6.570 +- 0.097      1.000    6.196    9.838    3.228",
        "       5.0       3     -9.000 +- 1.500" + " " * 23 + "(none sampled)"]
