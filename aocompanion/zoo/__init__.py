"""The shipped networks: the weights under ``weights/<preset>/``, their manifest (provenance,
training record, closed-loop metrics) and their installation into a preset's model directory.
One entry per shipped network; everything that lists or loads shipped weights reads it."""
