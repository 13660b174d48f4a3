"""Comparisons: agents x seeds as independent runs (:mod:`.runner`), their measures and statistics
(:mod:`.evidence`, :mod:`.stats`), and the tables, files and figures (:mod:`.report`)."""
