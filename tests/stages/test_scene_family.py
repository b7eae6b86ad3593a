"""scene=family through the CLI: a room of the family is the scene stage's output, its draw in
the summary; an index the family cannot fill, and a bad family key, exit 2 naming the problem."""

import json
import subprocess
import sys

from conftest_stages import run_project, singer_env


def _singer(project, store, *args):
    return subprocess.run([sys.executable, "-m", "singer", "--project", str(project), *args], cwd=project,
                          env=singer_env(store), capture_output=True, text=True, timeout=600)


def test_a_family_room_is_the_scene_and_an_impossible_one_exits_2(project, tmp_path):
    store = tmp_path / "store"
    family = ("scene=family", "scene.family.seed=4", "scene.family.index=1", "scene.density=0.5")
    run_project(project, store, "run", "scene", *family)
    shown = json.loads(run_project(project, store, "show", "scene", *family, "--json").stdout)
    drawn = shown["summary"]["family"]
    assert (drawn["family_seed"], drawn["index"]) == (4, 1) and len(drawn["size_m"]) == 3
    assert shown["summary"]["targets"] == ["green clock", "leafblower", "boxes"]

    crowded = _singer(project, store, "run", "scene", "scene=family", "scene.family.obstacles=[9,9]",
                      "scene.family.size_m=[[6.5,6.5],[5,5],[2.7,2.7]]", "scene.family.max_draws=2",
                      "scene.density=0.5")
    assert crowded.returncode == 2, crowded.stderr[-3000:]
    assert "no valid room in 2 draws; failed checks: placement 2" in crowded.stderr
    bad_key = _singer(project, store, "run", "scene", "scene=family", "scene.family.max_draws=0")
    assert bad_key.returncode == 2 and "scene.family.max_draws" in bad_key.stderr
