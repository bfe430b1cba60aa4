"""The `gspl` command line. Importing it sets the OpenMP defaults of every gspl process
(``common.thread_plan``) before anything loads torch."""

from common.thread_plan import apply_openmp_defaults

apply_openmp_defaults()
