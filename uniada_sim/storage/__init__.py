"""What is kept on disk: atomic files' users, recordings, perturbation artifacts, dataset loaders."""
