"""The paper's studies: what a study trains (:mod:`~torchrl_srpo.studies.definitions`), where its runs
train (:mod:`~torchrl_srpo.studies.backends`, each run a recipe process:
:mod:`~torchrl_srpo.studies.cell_process`), how its runs are scored
(:mod:`~torchrl_srpo.studies.evaluation`), and the statistics report
(:mod:`~torchrl_srpo.studies.statistics`, :mod:`~torchrl_srpo.studies.report`).

The top layer of the package: it builds on :mod:`torchrl_srpo.training` and below, nothing imports it.
"""
