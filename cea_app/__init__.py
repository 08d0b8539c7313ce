"""The application over the nodes and the core: the commands (``cea-train``, ``cea-evaluate``, ...),
the stack runner, the evaluation and the task and hyperparameter presets."""
