"""The demo world: generated towns written in the AV2 sensor-log layout (`town`), their painted crossings and lines
rendered through any camera rig (`render`), and the whole pipeline run on them (`demo`). Not part of the pipeline
itself: it only writes the inputs a user would otherwise download."""
