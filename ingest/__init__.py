"""Ingesters: NGSIM tables, EPA drive cycles and recorded V2X logs into the common trace."""
