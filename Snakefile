# deepcloth batch workflow: every scan of a folder or glob through the pipeline.
#
#   snakemake -j 2                                   # examples/*.obj → results/<scan>/<stage>/
#   snakemake -j 8 --config scans='scans/*.ply' deepcloth_config=my.yaml until=segment
#   snakemake -n                                     # dry run: list the jobs
#   snakemake -j 8 --config threads=2                # 4 jobs at a time, 2 threads each
#   snakemake --executor slurm -j 100 ...            # cluster (pip install snakemake-executor-plugin-slurm)
#
# Each rule is one stage and shells out to `deepcloth stage <name>`. Its `params` hold what that
# stage's cache key is made of and nothing else: the stage's RESOLVED config section, the shared
# sections it declares in SECTIONS, its VERSION, the package version and its weights' hashes. So a
# config change reruns exactly the affected jobs and those after them, a config file that restates
# the defaults reruns nothing, and a bumped VERSION reruns the stage (Snakemake deletes a job's
# outputs before it reruns it, so params that change for any other reason would throw cached
# results away). The resolved config reaches the job through the environment, never as a path in
# params or in the command (Snakemake tracks both). The cache inside each stage folder is the same
# one `deepcloth run` uses.
import glob
import json
import os
import shlex
import shutil
import sys
from pathlib import Path

from deepcloth.pipeline import config as dc_config
from deepcloth.pipeline import registry, runner
from deepcloth.scan.io import SUFFIXES

SCANS_GLOB = config.get("scans", "examples/*.obj")
RESULTS = config.get("results", "results")
DC_FILE = config.get("deepcloth_config", "")
DC_SETS = list(config.get("set", []))
UNTIL = config.get("until", list(registry.stages())[-1])
# one process per core: each job's numeric libraries (torch, OpenMP, BLAS) get this many threads
# (`--config threads=N` for fewer, bigger jobs; `snakemake -j N` runs N cores' worth of jobs)
THREADS = int(config.get("threads", 1))

if Path(SCANS_GLOB).is_dir():
    _paths = sorted(str(p) for p in Path(SCANS_GLOB).iterdir() if p.suffix.lower() in SUFFIXES)
else:
    _paths = sorted(glob.glob(SCANS_GLOB))
SCANS = {Path(p).stem: p for p in _paths}
STAGES = runner.select(None, UNTIL)
RESOLVED_SECTIONS = dc_config.resolve(registry.section_classes(), Path(DC_FILE) if DC_FILE else None, DC_SETS)
RESOLVED = dc_config.to_plain(RESOLVED_SECTIONS)
# every job reads the whole resolved config from here (`--config /dev/stdin`), so its cache keys are
# the ones `deepcloth run` computes; a cluster job re-reads this Snakefile and sets it again
CONFIG_ENV = "DEEPCLOTH_SNAKEMAKE_CONFIG"
os.environ[CONFIG_ENV] = json.dumps(RESOLVED, sort_keys=True)
# the deepcloth of this environment: the stage worker's client (deepcloth/pipeline/worker.py: it
# runs the command in the worker started below when one answers, else in its own process), or the
# command given as `--config deepcloth=...`
DEEPCLOTH = config.get("deepcloth") or f"{shlex.quote(sys.executable)} -m deepcloth.pipeline.worker"
# one worker process for the local jobs (`--config worker=0` to start each stage from scratch):
# it imports torch, Anny, open3d and the stages once and forks a child per job, which saves each
# job 4-6 s of start-up; cluster jobs (and a worker that is gone) run the CLI in their own process
WORKER = bool(int(config.get("worker", 1))) and not config.get("deepcloth")
_worker = {}
# breadth first: of the jobs ready to run, an earlier stage first (every scan's align before the
# first animate), so the scans move through the chain side by side and no core idles at the end
# while one scan's last stages run alone
PRIORITY = {stage: len(STAGES) - i for i, stage in enumerate(STAGES)}


def start_worker():
    import subprocess
    import tempfile

    from deepcloth.pipeline import worker

    folder = tempfile.mkdtemp(prefix="deepcloth-worker-")
    path = os.path.join(folder, "socket")
    env = dict(os.environ, **{v: str(THREADS) for v in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")})
    proc = subprocess.Popen(
        [sys.executable, "-m", "deepcloth.pipeline.worker", "serve", "--socket", path, "--parent", str(os.getpid())],
        env=env,
        stdin=subprocess.DEVNULL,
    )
    _worker.update(proc=proc, folder=folder)
    if worker.listening(path, 120, proc):
        os.environ[worker.ENV] = path
    else:
        print("deepcloth worker did not start; every stage starts in its own process", file=sys.stderr)


def stop_worker():
    proc = _worker.get("proc")
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=15)
        except Exception:
            proc.kill()
    if _worker.get("folder"):
        shutil.rmtree(_worker["folder"], ignore_errors=True)


onstart:
    if WORKER and workflow.local_exec:
        start_worker()


onsuccess:
    stop_worker()


onerror:
    stop_worker()


def stage_key(stage):
    """The parts of the stage's cache key besides its inputs (runner.key_parts: its resolved section
    and the shared ones it declares, its VERSION, the package version, weights and file hashes)."""
    return json.dumps(runner.key_parts(stage, RESOLVED_SECTIONS, RESOLVED), sort_keys=True)


def upstream_manifests(stage):
    return [f"{RESULTS}/{{scan}}/{up}/manifest.json" for up in registry.upstream(stage)]


def stage_shell(stage, extra=""):
    # Snakemake makes the output's folder before the job; deepcloth refuses a run folder holding
    # anything it did not write, so the (still empty) stage folder goes first
    return (
        'rmdir "$(dirname {output:q})" 2>/dev/null || true; '
        "export OMP_NUM_THREADS={threads} MKL_NUM_THREADS={threads} OPENBLAS_NUM_THREADS={threads}; "
        f'printf %s "${CONFIG_ENV}" | {DEEPCLOTH} -q stage {stage} --run {{params.run:q}}{extra} '
        "--no-saved-config --config /dev/stdin > {log:q} 2>&1"
    )


wildcard_constraints:
    scan="[^/]+",


rule all:
    input:
        expand(f"{RESULTS}/{{scan}}/{STAGES[-1]}/manifest.json", scan=SCANS),


rule cleanup:
    input:
        scan=lambda wc: SCANS[wc.scan],
    output:
        f"{RESULTS}/{{scan}}/cleanup/manifest.json",
    log:
        f"{RESULTS}/logs/{{scan}}/cleanup.log",
    priority: PRIORITY["cleanup"]
    conda:
        "workflow/envs/deepcloth.yaml"
    threads: THREADS
    params:
        key=stage_key("cleanup"),
        run=lambda wc: f"{RESULTS}/{wc.scan}",
    shell:
        stage_shell("cleanup", " --scan {input.scan:q}")


if "align" in STAGES:

    rule align:
        input:
            upstream_manifests("align"),
        output:
            f"{RESULTS}/{{scan}}/align/manifest.json",
        log:
            f"{RESULTS}/logs/{{scan}}/align.log",
        priority: PRIORITY["align"]
        conda:
            "workflow/envs/deepcloth.yaml"
        threads: THREADS
        params:
            key=stage_key("align"),
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        shell:
            stage_shell("align")


if "segment" in STAGES:

    rule segment:
        input:
            upstream_manifests("segment"),
        output:
            f"{RESULTS}/{{scan}}/segment/manifest.json",
        log:
            f"{RESULTS}/logs/{{scan}}/segment.log",
        priority: PRIORITY["segment"]
        conda:
            "workflow/envs/deepcloth.yaml"
        threads: THREADS
        params:
            key=stage_key("segment"),
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        shell:
            stage_shell("segment")


if "encode" in STAGES:

    rule encode:
        input:
            upstream_manifests("encode"),
        output:
            f"{RESULTS}/{{scan}}/encode/manifest.json",
        log:
            f"{RESULTS}/logs/{{scan}}/encode.log",
        priority: PRIORITY["encode"]
        conda:
            "workflow/envs/deepcloth.yaml"
        threads: THREADS
        params:
            key=stage_key("encode"),
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        shell:
            stage_shell("encode")


if "edit" in STAGES:

    rule edit:
        input:
            upstream_manifests("edit"),
        output:
            f"{RESULTS}/{{scan}}/edit/manifest.json",
        log:
            f"{RESULTS}/logs/{{scan}}/edit.log",
        priority: PRIORITY["edit"]
        conda:
            "workflow/envs/deepcloth.yaml"
        threads: THREADS
        params:
            key=stage_key("edit"),
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        shell:
            stage_shell("edit")


if "animate" in STAGES:

    rule animate:
        input:
            upstream_manifests("animate"),
        output:
            f"{RESULTS}/{{scan}}/animate/manifest.json",
        log:
            f"{RESULTS}/logs/{{scan}}/animate.log",
        priority: PRIORITY["animate"]
        conda:
            "workflow/envs/deepcloth.yaml"
        threads: THREADS
        params:
            key=stage_key("animate"),
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        shell:
            stage_shell("animate")
