"""Jobs over many input files on a Dask cluster, resumable (``--cluster``, ``merge``).

``cityweaver import|validate|generate INPUTS... --cluster local[:N]|ADDRESS -o OUT_DIR``
cuts the inputs into units (:mod:`.units`: a file, a zip member, a URL), runs each as one
Dask task (:mod:`.tasks`, :mod:`.commands`) that writes its own CityJSONSeq shard and record
(:mod:`.records`), and keeps ``manifest.json`` current (:mod:`.engine`); :mod:`.merge` joins
the shards. Dask is optional (``pip install 'cityweaver[cluster]'``): it is imported only
when a job runs, so importing this package costs nothing and needs no Dask.
"""

from cityweaver.cluster.engine import Job, JobResult, connect, run_job
from cityweaver.cluster.merge import MergeResult, canonical_text, merge
from cityweaver.cluster.units import Unit, plan_units

__all__ = ["Job", "JobResult", "MergeResult", "Unit", "canonical_text", "connect", "merge",
           "plan_units", "run_job"]
