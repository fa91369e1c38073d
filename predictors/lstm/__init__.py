"""The social LSTM: the model, its batches, training, the ensemble and its weights-only files."""
