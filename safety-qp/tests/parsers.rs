//! Every parser of outside input in the core answers arbitrary values with a value or an
//! error, never a panic: surfaces. (Request lines and the limits' TOML are `safety-wire`'s.)

use proptest::prelude::*;
use safety_qp::*;

fn config() -> ProptestConfig {
    ProptestConfig {
        cases: 2_000,
        failure_persistence: None,
        ..ProptestConfig::default()
    }
}

proptest! {
    #![proptest_config(config())]

    #[test]
    fn arbitrary_surfaces_are_validated_not_trusted(
        nx in 0usize..6, ny in 0usize..6, heights in prop::collection::vec(prop::num::f64::ANY, 0..40),
        spacing in prop::num::f64::ANY, triangles in prop::collection::vec(prop::array::uniform3(0u32..12), 0..6),
        vertices in prop::collection::vec(prop::array::uniform3(-1.0f64..1.0), 0..10),
    ) {
        let map = SurfaceSpec::HeightMap { origin_m: [0.0, 0.0], spacing_m: spacing, nx, ny, heights_m: heights };
        if let Ok(surface) = BodySurface::from_spec(&map) {
            let _ = surface.query(&nalgebra::Vector3::new(0.1, 0.2, 0.3));
        }
        let mesh = SurfaceSpec::Mesh { vertices_m: vertices, triangles };
        if let Ok(surface) = BodySurface::from_spec(&mesh) {
            let q = surface.query(&nalgebra::Vector3::new(0.1, 0.2, 0.3));
            prop_assert!(q.distance_m.is_finite());
        }
    }
}
