"""Jobs over many input files on a Dask cluster, resumable (``--cluster``, ``merge``).

``cityweaver import|validate|generate INPUTS... --cluster local[:N]|ADDRESS -o OUT_DIR``
cuts the inputs into units (:mod:`.units`: a file, a zip member, a URL), runs each as one
Dask task (:mod:`.tasks` around the command's own work: :mod:`.imports`, :mod:`.validation`,
:mod:`.generation`) that writes its own CityJSONSeq shard and record (:mod:`.records`), and
keeps ``manifest.json`` current (:mod:`.engine`); :mod:`.merge` joins the shards. Dask is
optional (``pip install 'cityweaver[cluster]'``): it is imported only when a job runs. This
package imports none of its modules: each command loads only what it uses (``import`` must
not pay for the generator's torch and scipy).
"""
