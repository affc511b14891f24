"""Training sweeps on Ray Tune: plants x algorithms x seeds x hyperparameters, the best chosen by the bench.

Each trial is one ``cfdeploy train`` run (``cfdeploy.training.train.train``, TD-MPC2
through the same entry) in its own directory, ``<out>/trials/<plant>-<algo>-seed<seed>-<id>/``:
its ONNX model with its card, its ``.train.json`` and its learning curve. The
trial then measures its exported policy on its plant's benchmark tests with
the bench's own code (``cfdeploy.study.bench``: ``bench_tests`` and ``run_job``,
the nominal and perturbed tests, the AUV's operational one, the Crazyflie's
realistic vehicle; a noisy test over ``eval_seeds`` seeds) and reports its
score: minus the mean, over those tests, of the selection metric (ISE by
default; lower is better), and the fraction of its runs the bench calls
stable. A trial with a run the loop stopped (diverged, faulted), or without
the metric on some run (a step that never settled has no t_s), is rejected.
The bench's tests rank controllers by what they do in closed loop, which the
training return (a discounted, clipped reward on random references) does not.

The best trial per plant and algorithm is the one with the most stable runs,
and among those the highest score; its files are copied to ``<out>/best/<plant>/``; ``<out>/sweep.json`` holds every
trial's settings, status and figures.

A grid (``grid``: a list of values per hyperparameter) runs as one Tune
experiment over every combination. A search (``search="optuna"``) runs one
experiment per plant, algorithm and seed, in which Optuna proposes ``trials``
settings from ``space`` (ranges per hyperparameter), told each trial's score.
Hopeless trials are stopped early (``early_stop``): ASHA, or the median
stopping rule, on the mean return of the last ten episodes, reported at every
episode's end, each (plant, algorithm) compared only with its own kind (returns
of different plants do not compare), and only where it has three trials or more. Ray is imported inside the driver's functions only (``driver.py``).
"""
