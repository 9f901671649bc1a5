"""The random stress harness of the fusion bound (`bench/fusion_stress.py`): its sources have the
faults it says, its verdicts are the bound's, and the case that once drove P to overflow (a
burst with x and y grossly off and z trusted, docs/fusion.md) now ends finite.
"""

import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:  # bench/ is a folder of scripts next to the package
    sys.path.insert(0, str(ROOT))

from bench import fusion_stress  # noqa: E402


def test_drawn_sources_have_the_faults_they_report():
    truth = np.tile([1.5, 0.1, -0.05], (120, 1))
    seen = set()
    for seed in range(40):
        mean, cov, faults, at_start = fusion_stress.draw_source(np.random.default_rng(seed), truth)
        seen |= set(faults)
        sigma = np.asarray(faults["sigma"]) * np.asarray(faults["claim_factor"])
        np.testing.assert_allclose(
            np.sqrt(np.diagonal(cov, axis1=1, axis2=2)), np.tile(sigma, (120, 1)), rtol=2e-2
        )
        if "dropout" in faults:
            k0, length = faults["dropout"]
            assert np.isnan(mean[k0 : k0 + length]).all()
        if "failure" in faults:
            k0, length, offset = faults["failure"]
            assert at_start == (k0 < fusion_stress.FRAMES_TO_START)
            ok = np.isfinite(mean[:, 0])
            inside = np.zeros(120, bool)
            inside[k0 : k0 + length] = True
            # the failure's frames are off by about its offset (errors are a few tenths)
            if (inside & ok).any() and abs(offset[0]) > 3:
                err = mean[inside & ok, 0] - truth[inside & ok, 0]
                assert abs(np.median(err) - offset[0]) < 1.5
    assert {"bias", "x_scale", "bursts", "failure", "dropout"} <= seen


def test_summary_counts_and_excess():
    rows = [
        {"within": True, "finite": True, "faults": {"bias": [0, 0, 0]}, "bound": [1, 1, 1],
         "cvrdcnet_ekf_vm": [0.5, 0.5, 0.5], "cvrdcnet_ekf_vm_sigma": [0.9, 0.1, 0.1]},
        {"within": False, "finite": True, "faults": {"failure": [0, 9, [1, 1, 1]]},
         "bound": [1, 1, 1], "cvrdcnet_ekf_vm": [2.5, 0.5, 0.5],
         "cvrdcnet_ekf_vm_sigma": [0.9, 0.1, 0.1]},
    ]  # fmt: skip
    s = fusion_stress.summarise_rows(rows)
    assert (s["cases"], s["within"], s["finite"]) == (2, 1, 2)
    assert s["outside_by_fault"]["failure"] == [1, 1] and s["outside_by_fault"]["bias"] == [0, 1]
    assert s["worst_excess"] == 2.5


def test_the_case_that_overflowed_p_ends_finite():
    row = fusion_stress.run_case(2)
    assert row["finite"], row
    bound = np.asarray(row["bound"])
    maes = [np.asarray(row[name]) for name in fusion_stress.FUSED]
    assert row["within"] == all(np.all(mae <= bound) for mae in maes)  # the bound's verdict
    assert all(np.all(np.isfinite(mae)) for mae in maes)
