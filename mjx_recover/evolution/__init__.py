"""Evolution: the paper's GA, fitness, the evaluators that score a population, the loop, starts, the repertoire."""
