"""What facefit writes: output folders, their files and the HTML reports.

- :mod:`facefit.output.folders`: the output-folder rules (checked before any work) and the
  small file writers the folders share (atomic writing and manifests are
  :mod:`facefit._atomic`, which the core's own writers use too);
- :mod:`facefit.output.personalization`: the ``facefit personalize`` folder;
- :mod:`facefit.output.tracking`: the ``facefit track`` folder and ``coefficients.csv``;
- :mod:`facefit.output.video`: the ``facefit track-video`` folder;
- :mod:`facefit.output.html`: the HTML report pages, tables and heat-map pictures;
- :mod:`facefit.output.personalization_report`, :mod:`facefit.output.tracking_report`:
  the reports of personalisation and tracking;
- :mod:`facefit.output.viewer`: their interactive plotly parts (3D view, charts).

This layer sits above :mod:`facefit.fitting`; the core (models, geometry, fitting,
animation) imports neither it nor :mod:`facefit.render`.
"""
