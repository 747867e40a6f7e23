"""Scene builders: procedural scenes written as .blend files (templates and the demo, `builtin`; the tests'
and benches' `slab_and_sphere`; the stability suite's `failure_cases`)."""
