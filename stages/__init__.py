"""The glue: one module per pipeline stage, reading inputs, calling the library, writing outputs."""
