# deepcloth batch workflow: every scan of a folder or glob through the pipeline.
#
#   snakemake -j 2                                   # examples/*.obj → results/<scan>/<stage>/
#   snakemake -j 8 --config scans='scans/*.ply' deepcloth_config=my.yaml until=segment
#   snakemake -n                                     # dry run: list the jobs
#   snakemake --executor slurm -j 100 ...            # cluster (pip install snakemake-executor-plugin-slurm)
#
# Each rule is one stage and shells out to `deepcloth stage <name>`; its `params` hold that stage's
# resolved config section (and the shared sections it reads), so a config change reruns exactly
# the affected jobs and those after them. The cache inside each stage folder is the same one
# `deepcloth run` uses.
import glob
import json
import shlex
import shutil
import sys
from pathlib import Path

from deepcloth.pipeline import config as dc_config
from deepcloth.pipeline import registry, runner

SCANS_GLOB = config.get("scans", "examples/*.obj")
RESULTS = config.get("results", "results")
DC_FILE = config.get("deepcloth_config", "")
DC_SETS = list(config.get("set", []))
UNTIL = config.get("until", list(registry.stages())[-1])

_paths = sorted(glob.glob(SCANS_GLOB)) or ([SCANS_GLOB] if Path(SCANS_GLOB).is_dir() else [])
if Path(SCANS_GLOB).is_dir():
    _paths = sorted(str(p) for p in Path(SCANS_GLOB).iterdir()
                    if p.suffix.lower() in (".ply", ".obj", ".stl", ".off", ".glb", ".pcd", ".xyz"))
SCANS = {Path(p).stem: p for p in _paths}
STAGES = runner.select(None, UNTIL)
RESOLVED = dc_config.to_plain(runner.resolve_config(None, Path(DC_FILE) if DC_FILE else None, DC_SETS, reuse_saved=False))
# the deepcloth of this environment: on PATH, else the interpreter running Snakemake
DEEPCLOTH = config.get("deepcloth") or shutil.which("deepcloth") or f"{shlex.quote(sys.executable)} -m deepcloth.cli"
CFG_ARGS = " ".join([f"--config {DC_FILE}" if DC_FILE else ""] + [f"--set '{s}'" for s in DC_SETS])


def stage_params(stage):
    mod = registry.get(stage)
    return json.dumps({s: RESOLVED[s] for s in (stage, *getattr(mod, "SECTIONS", ()))}, sort_keys=True)


def upstream_manifests(stage):
    return [f"{RESULTS}/{{scan}}/{up}/manifest.json" for up in registry.upstream(stage)]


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
    params:
        section=stage_params("cleanup"),
        cfg=CFG_ARGS,
        run=lambda wc: f"{RESULTS}/{wc.scan}",
    log:
        f"{RESULTS}/{{scan}}/logs/snakemake-cleanup.log",
    conda:
        "workflow/envs/deepcloth.yaml"
    shell:
        f"{DEEPCLOTH} -q stage cleanup --run {{params.run}} --scan {{input.scan}} "
        "--no-saved-config {params.cfg} > {log} 2>&1"


if "align" in STAGES:

    rule align:
        input:
            upstream_manifests("align"),
        output:
            f"{RESULTS}/{{scan}}/align/manifest.json",
        params:
            section=stage_params("align"),
            cfg=CFG_ARGS,
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        log:
            f"{RESULTS}/{{scan}}/logs/snakemake-align.log",
        conda:
            "workflow/envs/deepcloth.yaml"
        shell:
            f"{DEEPCLOTH} -q stage align --run {{params.run}} --no-saved-config {{params.cfg}} > {{log}} 2>&1"


if "segment" in STAGES:

    rule segment:
        input:
            upstream_manifests("segment"),
        output:
            f"{RESULTS}/{{scan}}/segment/manifest.json",
        params:
            section=stage_params("segment"),
            cfg=CFG_ARGS,
            run=lambda wc: f"{RESULTS}/{wc.scan}",
        log:
            f"{RESULTS}/{{scan}}/logs/snakemake-segment.log",
        conda:
            "workflow/envs/deepcloth.yaml"
        shell:
            f"{DEEPCLOTH} -q stage segment --run {{params.run}} --no-saved-config {{params.cfg}} > {{log}} 2>&1"
