"""sepa's benchmark suite (`make bench`, `python -m bench`): timing is measured and reported here,
never asserted by unit tests. See bench/__main__.py for the sections and options."""
