"""The project's own driving policies: architectures, agent folders, training, model cards."""
