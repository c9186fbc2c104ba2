"""The paper layer: the experiments behind each figure, the controller registry they and the
plots, claims, summary and headline points read, the error budget, the physics checks, the
claims table and ``aoc reproduce``, which runs the figure notebooks."""
