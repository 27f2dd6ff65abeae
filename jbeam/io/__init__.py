"""What leaves the library: controller files, python-control interop, reports, the
design summary and figures. Imports :mod:`jbeam.search` and below.
"""
