"""A run directory's life: start and resume a fleet run (``run``), continue it with more rounds
(``extend``), join runs on other seeds (``combine``), score it again (``rescore``), seeds in their own
processes (``processes``), and the directory's format (``rundir``)."""
