"""docs/analysis/protocols.md's tables are the published studies' (never retyped)."""

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_the_protocol_analysis_tables_are_generated_from_the_published_studies():
    proc = subprocess.run([sys.executable, str(REPO / "docs" / "analysis" / "selection_effects.py"), "--check"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


def test_the_deploy_outcome_tables_are_generated_from_the_published_results():
    proc = subprocess.run([sys.executable, str(REPO / "docs" / "analysis" / "deploy_outcomes.py"), "--check"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
