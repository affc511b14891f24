"""The README's set-up is what CI runs: the two must not drift apart."""

from repo_paths import ROOT


def test_ci_runs_exactly_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    ci = (ROOT / ".ci" / "run").read_text()
    command = next(line.strip() for line in readme.splitlines() if "pytest" in line and "pip install" in line)
    assert command in ci.splitlines()


def test_readme_first_command_runs_the_main_job_on_the_software_plant():
    readme = (ROOT / "README.md").read_text()
    first = next(line.strip() for line in readme.splitlines() if line.strip().startswith("python3 -m venv"))
    assert first.endswith("cfdeploy sim --plant nmp --controller lqi")
