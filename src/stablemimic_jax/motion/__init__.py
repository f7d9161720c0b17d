"""Reference motions: file formats, LAFAN1 conversion, get-up segments, the jit-side library."""
