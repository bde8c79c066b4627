"""The application layer: the one per-log pipeline, the audit and the output guard.

It sits at the top of the import graph (``tests/test_layers.py`` checks every pair): it
may import the core (:mod:`forensic`), the ingesters (:mod:`ingest`) and the renderers
(:mod:`reports`); none of them imports it. The command line (:mod:`forensic.cli`) is the
other half of this layer: each command parses options into the typed values here and
calls one function.
"""
