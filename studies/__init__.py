"""rbve.studies: the paper's studies and tables (bsuite study, Atari table, analyses, memory coverage, demo)."""
