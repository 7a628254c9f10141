"""Test configuration: offline, deterministic, no writes outside temp dirs."""

import os
import tempfile

from hypothesis import HealthCheck, settings

# the catalog cache goes to a throw-away directory unless the caller chose one
os.environ.setdefault("FGCAL_CACHE_DIR", tempfile.mkdtemp(prefix="fgcal-test-cache-"))

# CI runs the same examples every time (derandomize); no example database is written
settings.register_profile("default", derandomize=True, database=None, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))

# astropy: bundled IERS tables only, never a download (as factorgraph_cal.sky.astrometry itself sets)
from astropy.utils import iers  # noqa: E402

iers.conf.auto_download = False
iers.conf.auto_max_age = None


# ---------------------------------------------------------------------------- the slow tests (issue 29)
# `python -m pytest -m "not slow"` is the quick run; CI (.ci/run) and the README's test command run all.
# Chosen from one full run's `--durations=60` (2026-12-22, README *Tests*): every test of 10 s or more
# on the shared 2-core machine, and the modules whose shared set-up is that slow.
SLOW_MODULES = {"test_outputs_property.py", "test_imu_attitude.py", "test_openstartracker.py", "test_imu_report.py",
                "test_imu_accel.py", "test_imu_montecarlo.py", "test_imu_two_stage.py", "test_own_data_tutorial.py"}
SLOW_FIXTURES = {"test_detection_record.py": {"pipeline"}, "test_batch.py": {"both_engines"},
                 "test_identify.py": {"esa_db"}}
SLOW_TESTS = {
    "test_noise.py": {"test_faint_limit_study_matches_its_prediction", "test_report_plots_the_noise_model",
                      "test_brightness_model_is_in_results_and_no_worse_than_one_level"},
    "test_identify.py": {"test_esa_single_camera_intrinsic_calibration",
                         "test_detect_session_carries_a_turn_through_the_measured_relative_orientation"},
    "test_detection_record.py": {"test_the_study_on_the_calibrated_session_reads_the_record"},
    "test_cli.py": {"test_detect_warns_when_nothing_is_identified", "test_console_script_and_module_agree",
                    "test_sigterm_during_calibrate_leaves_nothing_half_written"},
    "test_compare.py": {"test_three_nights_give_the_trend_and_the_stability_test", "test_a_batch_folder_gives_all_its_nights",
                        "test_fgcal_compare_writes_its_outputs_and_exit_codes"},
    "test_virtual_camera.py": {"test_study_with_near_miss_duplicate_ids_matches_its_prediction", "test_study_command",
                               "test_study_against_the_truth_matches_its_prediction",
                               "test_predicted_sigma_matches_the_error_against_true_attitudes"},
    "test_outputs.py": {"test_a_hand_edited_montecarlo_run_is_refused_or_redone",
                        "test_sigterm_in_the_commit_of_a_real_calibration"},
    "test_night_two.py": {"test_study_on_night_two_is_measured_against_its_own_attitudes"},
    "test_montecarlo.py": {"test_small_study_end_to_end_and_resumed"},
    "test_calibrate.py": {"test_sessions_that_cannot_be_calibrated_are_named", "test_two_percent_wrong_ids_robust_vs_not"},
    "test_imu_calibration.py": {"test_a_5_ms_clock_offset_is_recovered_when_the_frames_see_the_mount_move",
                                "test_a_random_walk_bias_is_followed_frame_by_frame"},
    "test_families.py": {"test_family_section_in_results"},
    "test_session_fuzz.py": {"test_fuzz_toml_keys_and_values"},
    "test_init.py": {"test_outputs_links_and_reruns"},
    "test_invalid_corpus.py": {"test_fgcal_info_process_exit_status_and_no_traceback"},
    "test_rig_calibration.py": {"test_without_a_temperature_auto_finds_the_change_and_fits_the_drift",
                                "test_report_shows_the_verdict_and_each_position_against_time_and_temperature"},
    "test_evaluate_cli.py": {"test_imu_errors_equal_the_imu_studies"},
}


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        module = item.path.name
        name = item.originalname if hasattr(item, "originalname") else item.name
        if (module in SLOW_MODULES or name in SLOW_TESTS.get(module, ())
                or SLOW_FIXTURES.get(module, set()) & set(getattr(item, "fixturenames", ()))):
            item.add_marker(pytest.mark.slow)
