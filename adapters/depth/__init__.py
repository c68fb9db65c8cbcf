"""Perception from depth geometry, no model: the ``support`` workspace namer (what each object stands on)
and the ``depth-plane`` segmenter (a detection box cut to its horizontal plane, and the surfaces the namer
fitted); their configs in ``config``."""
