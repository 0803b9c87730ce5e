"""Pure JAX kernels, single-lane or vectorised, that the integrator composes: vector helpers
(``vecmath``), sampling and the counter RNG (``sampling``), detached sampling for derivatives
(``ad``), fusion fences (``fusion``), camera rays (``camera``), ray/shape intersection
(``shapes``, ``bvh``), the BSDF lobes (``materials``), next-event estimation (``lights``),
homogeneous media (``media``) and the film (``film``). None imports the host side."""
