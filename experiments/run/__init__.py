"""Running a team: the launcher, fork server, recorder, in-process twin, run folder, fault injection, sweeps and studies."""
