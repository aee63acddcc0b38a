# Synthetic training data in parallel: one job per garment (build + drape), one per garment's
# sequences (simulation), then the manifest. Each job is a `deepcloth synth` call, so the same
# workflow runs on one machine (`snakemake -s workflow/synth.smk -j N`) or on a cluster with an
# executor plugin (e.g. `--executor slurm`). Warp runs CPU kernels on one thread: use -j = cores.
#
#   snakemake -s workflow/synth.smk -j 2 --config out=runs/synth garments=30 seed=0
#   snakemake -s workflow/synth.smk -j 2 --config out=runs/synth garments=30 prepare=1   # + map tensors
#
# Every output is a record JSON written atomically after its shard, so an interrupted run resumes
# (snakemake re-runs only missing outputs; the commands themselves also skip finished items).

import shlex
from pathlib import Path
import shutil
import sys

# the deepcloth of this environment: on PATH, else the interpreter running Snakemake
DEEPCLOTH = config.get("deepcloth") or shutil.which("deepcloth") or f"{shlex.quote(sys.executable)} -m deepcloth.cli"
OUT = config.get("out", "runs/synth")
N = int(config.get("garments", 20))
SEQ = int(config.get("sequences_per_garment", 1))
PLAN_OPTS = " ".join(
    f"--{k.replace('_', '-')} {shlex.quote(str(config[k]))}"
    for k in (
        "garments",
        "seed",
        "kinds",
        "sequences_per_garment",
        "seconds",
        "fps",
        "vertices",
        "drape_seconds",
        "substeps",
        "iterations",
        "edge",
        "max_vertices",
        "max_blend_accel",
    )
    if k in config
)
IDS = [f"{i:05d}" for i in range(N)]


def prepared_index():
    """Where `deepcloth synth prepare` puts the tensors for the representation config (default, or the
    representation: section of config file `deepcloth_config`)."""
    from deepcloth.pipeline.config import resolve
    from deepcloth.pipeline.registry import section_classes
    from deepcloth.synth.prepare import prepared_dir

    rep = resolve(section_classes(), config.get("deepcloth_config"))["representation"]
    return str(prepared_dir(OUT, rep) / "index.json")


CFG_OPT = f"--config {shlex.quote(config['deepcloth_config'])}" if config.get("deepcloth_config") else ""
ENV = "envs/deepcloth.yaml"


def dataset_folder(path, up=1):
    """The dataset folder of one of its files (``up`` levels above it)."""
    return str(Path(path).parents[up - 1])


rule all:
    input:
        prepared_index() if config.get("prepare") else f"{OUT}/manifest.json",


rule plan:
    output:
        f"{OUT}/plan.json",
    log:
        f"{OUT}/logs/plan.log",
    conda:
        ENV
    params:
        out=lambda wc, output: dataset_folder(output[0]),
    shell:
        f"{DEEPCLOTH} synth init {{params.out:q}} {PLAN_OPTS} > {{log:q}} 2>&1"


rule garment:
    input:
        f"{OUT}/plan.json",
    output:
        f"{OUT}/garments/g{{i}}.json",
    log:
        f"{OUT}/logs/garment_{{i}}.log",
    conda:
        ENV
    params:
        out=lambda wc, input: dataset_folder(input[0]),
    shell:
        f"nice {DEEPCLOTH} synth garments {{params.out:q}} --only {{wildcards.i}} > {{log:q}} 2>&1"


rule sequences:
    input:
        f"{OUT}/garments/g{{i}}.json",
    output:
        [f"{OUT}/sequences/g{{i}}_s{j:02d}.json" for j in range(SEQ)],
    log:
        f"{OUT}/logs/sequences_{{i}}.log",
    conda:
        ENV
    params:
        out=lambda wc, input: dataset_folder(input[0], 2),
    shell:
        f"nice {DEEPCLOTH} synth sequences {{params.out:q}} --only {{wildcards.i}} > {{log:q}} 2>&1"


rule manifest:
    input:
        expand(f"{OUT}/garments/g{{i}}.json", i=IDS),
        expand(f"{OUT}/sequences/g{{i}}_s{{j}}.json", i=IDS, j=[f"{j:02d}" for j in range(SEQ)]),
    output:
        f"{OUT}/manifest.json",
    log:
        f"{OUT}/logs/manifest.log",
    conda:
        ENV
    params:
        out=lambda wc, output: dataset_folder(output[0]),
    shell:
        f"{DEEPCLOTH} synth manifest {{params.out:q}} > {{log:q}} 2>&1"


rule prepare:
    input:
        f"{OUT}/manifest.json",
    output:
        prepared_index(),
    log:
        f"{OUT}/logs/prepare.log",
    conda:
        ENV
    params:
        out=lambda wc, input: dataset_folder(input[0]),
    shell:
        f"nice {DEEPCLOTH} synth prepare {{params.out:q}} {CFG_OPT} > {{log:q}} 2>&1"
