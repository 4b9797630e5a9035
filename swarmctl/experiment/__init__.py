"""Fast-time Monte Carlo experiments: episodes batched along the flocking law's batch axis.

    from swarmctl.experiment import load_experiment, run_experiment
    result = run_experiment(load_experiment("missions/paper-obstacles.yaml"), ["adaptive", "conventional"])

See docs/experiments.md for the experiment file format and the command line.
"""
