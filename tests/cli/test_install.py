"""A wheel of the package carries its robots: built, installed into a fresh venv, run elsewhere."""

import pytest
import pathlib
import subprocess
import sys
import sysconfig
import venv


@pytest.mark.slow
def test_the_wheel_installs_and_runs_the_main_job_from_another_folder(tmp_path):
  root = pathlib.Path(__file__).resolve().parents[2]
  build = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path / "dist"),
                          str(root)], capture_output=True, text=True, timeout=600)
  assert build.returncode == 0, build.stderr[-2000:]
  assert "Deprecat" not in build.stderr, build.stderr[-2000:]  # e.g. setuptools' license-field warning
  (wheel,) = (tmp_path / "dist").glob("mjx_recover-*.whl")
  env_dir = tmp_path / "venv"
  venv.create(env_dir, with_pip=True)
  python = env_dir / "bin" / "python"
  # The dependencies come from this environment (no download); the package only from the wheel.
  site = subprocess.run([str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                        capture_output=True, text=True, check=True).stdout.strip()
  (pathlib.Path(site) / "deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n")
  install = subprocess.run([str(python), "-m", "pip", "install", "-q", "--no-deps", str(wheel)],
                           capture_output=True, text=True, timeout=300)
  assert install.returncode == 0, install.stderr[-2000:]
  elsewhere = tmp_path / "elsewhere"
  elsewhere.mkdir()
  where = subprocess.run([str(python), "-c", "import mjx_recover.sim.robot as r; print(r.__file__, r.DEFAULT_XML)"],
                         capture_output=True, text=True, cwd=elsewhere, check=True).stdout.split()
  assert where[0].startswith(site) and where[1].startswith(site), where  # not the checkout's copy
  run = subprocess.run([str(python), "-m", "mjx_recover.run", "--quick", "--generations", "1", "--population", "4",
                        "--recovery-runs", "1", "--episode-seconds", "2", "--intact-episodes", "4", "--watch", "1", "--out", "r"],
                       capture_output=True, text=True, cwd=elsewhere, timeout=600)
  assert run.returncode == 0, run.stderr[-2000:]
  assert (elsewhere / "r" / "table2.md").is_file() and (elsewhere / "r" / "summary.json").is_file()
