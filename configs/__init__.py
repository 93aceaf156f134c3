"""Named presets of ``ns-cage-deform`` (``--preset NAME``), one YAML file each.

A preset is data: a ``description`` and the job settings it changes from the defaults of
:class:`cagegs_ns.job.Job` (same nesting: ``learn``, ``deform``, ``selection``, ...). Flags given on
the command line change single settings on top of the preset. This folder is installed as the
package ``cagegs_ns.configs``.
"""
