"""What a volume holds, for choosing iso values: :mod:`.summary` (size, placement, value
range, histogram-based iso suggestions), shown by ``mitsuba-trilinear info``."""
