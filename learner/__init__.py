"""The learner: replay buffer with reward relabelling, kNN-entropy pre-training and SAC."""
