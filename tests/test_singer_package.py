"""Importing singer sets oneMKL's reproducible-math mode before torch loads, and keeps a user's own setting."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from singer import REPRODUCIBLE_MATH_ENV

PROBE = ("import singer, torch; a = torch.ones(8, 8); a @ a; "
         "print('torch.mkl', torch.backends.mkl.is_available())")


def _env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in REPRODUCIBLE_MATH_ENV and k != "MKL_VERBOSE"}
    env.update(extra)
    return env


def test_import_sets_reproducible_math_in_mkl():
    proc = subprocess.run([sys.executable, "-c", PROBE], env=_env(MKL_VERBOSE="1"), capture_output=True,
                          text=True, check=True)
    if "torch.mkl True" not in proc.stdout:
        pytest.skip("this torch has no oneMKL")
    calls = [line for line in proc.stdout.splitlines() if "SGEMM" in line]
    assert calls, proc.stdout
    assert all("CNR:AUTO" in line and "Dyn:0" in line for line in calls), calls


def test_a_users_own_setting_is_kept():
    code = "import os, singer; print(os.environ['MKL_CBWR'], os.environ['MKL_DYNAMIC'])"
    proc = subprocess.run([sys.executable, "-c", code], env=_env(MKL_CBWR="COMPATIBLE"), capture_output=True,
                          text=True, check=True)
    assert proc.stdout.split() == ["COMPATIBLE", "FALSE"]
