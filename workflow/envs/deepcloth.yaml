# Software of every rule of the Snakefile (for `snakemake --use-conda`); the same as pyproject.toml.
channels:
  - conda-forge
dependencies:
  - python=3.11
  - pip
  - pip:
      - -e ../..
