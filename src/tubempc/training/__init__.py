"""Training: everything that runs the loop to make the learned artefacts: plant data over an
operating envelope, datasets and their file, the residual network's training (torch), and
W_err estimation. Above `sim/`, below `experiments/`."""
