use super::*;
use rand::SeedableRng;

type Boxes<'a> = &'a [([f32; 3], [f32; 3])];

/// A physics world with only the terrain: the ground half-space at `ground_z` and boxes.
fn scene_at(ground_z: f32, boxes: Boxes) -> PhysicsWorld {
    let mut w = PhysicsWorld::new();
    let g = w.insert_body(RigidBodyBuilder::fixed());
    w.insert_collider(
        ColliderBuilder::new(SharedShape::halfspace(Vector::Z))
            .translation(Vector::new(0.0, 0.0, ground_z)),
        Some(g),
    );
    for (c, h) in boxes {
        w.insert_collider(
            ColliderBuilder::cuboid(h[0], h[1], h[2]).translation(Vector::from(*c)),
            Some(g),
        );
    }
    w.detect_collisions(&(), &());
    w
}

/// Runs `f` over the same scene with each backend; returns what each gave.
fn each_backend<T>(ground_z: f32, boxes: Boxes, f: impl Fn(&RayScene) -> T) -> Vec<T> {
    let w = scene_at(ground_z, boxes);
    let t = TerrainRays::new(boxes.iter().copied(), ground_z);
    vec![f(&RayScene::Terrain(&t)), f(&RayScene::pipeline(&w))]
}

#[test]
fn wall_at_known_distance_gives_known_depth_at_centre() {
    // A wall whose face is at x = 1.5; a level camera at the origin, 1 m up.
    let wall: Boxes = &[([2.0, 0.0, 1.0], [0.5, 5.0, 2.0])];
    let cam = Pinhole::from_fov(24, 32, 87.0, 58.0);
    let images = each_backend(0.0, wall, |qp| {
        let mut img = vec![0.0; 24 * 32];
        render_depth(qp, Pose::from_translation(Vector::new(0.0, 0.0, 1.0)), &cam, 4.0, &mut img);
        // The four centre pixels straddle the axis: all at the wall's depth (a plane
        // normal to the optical axis has one depth everywhere).
        for (i, j) in [(11, 15), (11, 16), (12, 15), (12, 16)] {
            assert!((img[i * 32 + j] - 1.5).abs() < 1e-4, "pixel ({i},{j}) = {}", img[i * 32 + j]);
        }
        assert!(
            img.iter().all(|&d| (d - 1.5).abs() < 1e-3),
            "a fronto-parallel wall fills the view at one depth"
        );
        // Out of range is clipped to far.
        let mut far = vec![0.0; 24 * 32];
        render_depth(qp, Pose::from_translation(Vector::new(-10.0, 0.0, 1.0)), &cam, 4.0, &mut far);
        assert!(far[12 * 32 + 16] == 4.0);
        // Pitched down 26 deg from 0.3 m up: lower rows see the ground nearer.
        let pitched = Pose::from_parts(
            Vector::new(-5.0, 0.0, 0.3),
            Rotation::from_rotation_y(26f32.to_radians()),
        );
        let mut ground = vec![0.0; 24 * 32];
        render_depth(qp, pitched, &cam, 4.0, &mut ground);
        assert!(
            ground[23 * 32 + 16] < ground[12 * 32 + 16],
            "lower rows are nearer on flat ground"
        );
        ground
    });
    let diff = images[0].iter().zip(&images[1]).map(|(a, b)| (a - b).abs()).fold(0.0, f32::max);
    assert!(diff < 1e-4, "both backends see the same scene: {diff}");
}

#[test]
fn overhang_in_up_face_not_down_face_and_gap_in_foot_depth() {
    let cfg = CubeConfig::default();
    let n = cfg.resolution;
    let base = Vector::new(0.0, 0.0, 0.3);
    let cube = |qp: &RayScene| {
        let mut img = vec![0.0; 5 * n * n];
        render_cube(qp, base, 0.3, &cfg, &mut img);
        img
    };
    // An overhang slab from z 0.5 to 0.6 over x in [-1, 1].
    let under = each_backend(0.0, &[([0.0, 0.0, 0.55], [1.0, 2.0, 0.05])], cube);
    let clear = each_backend(0.0, &[], cube);
    let face = |img: &[f32], f: usize| img[f * n * n..(f + 1) * n * n].to_vec();
    for (under, clear) in under.iter().zip(&clear) {
        let up = face(under, 1);
        let centre = up[(n / 2) * n + n / 2];
        assert!(
            (centre - 0.2).abs() < 1e-3,
            "the overhang underside is 0.2 m above the base: {centre}"
        );
        assert!(face(clear, 1).iter().all(|&d| d == cfg.range), "nothing above in the open");
        assert_eq!(face(under, 2), face(clear, 2), "the down face does not see the overhang");
        assert!(
            face(under, 2).iter().all(|&d| (d - 0.3).abs() < 1e-3),
            "flat ground at 0.3 m below: {:?}",
            &face(under, 2)[..4]
        );
    }

    // A gap: the floor is a slab with a hole between x = 0.2 and x = 1.0; the ground
    // half-space is 1.2 m down.
    let fc = FootConfig::default();
    let feet = [
        Vector::new(0.0, 0.1, 0.022),
        Vector::new(0.0, -0.1, 0.022),
        Vector::new(0.6, 0.1, 0.022),
        Vector::new(-0.4, -0.1, 0.022),
    ];
    let slabs: Boxes = &[([-2.4, 0.0, -0.6], [2.6, 2.0, 0.6]), ([3.0, 0.0, -0.6], [2.0, 2.0, 0.6])];
    for fd in each_backend(-1.2, slabs, |qp| {
        let mut fd = vec![0.0; fc.len()];
        foot_depth(qp, &feet, 0.0, &fc, &mut fd);
        fd
    }) {
        let per = fc.grid * fc.grid;
        assert!(
            fd[2 * per..3 * per].iter().all(|&d| d == fc.range),
            "foot over the gap sees nothing within range"
        );
        assert!(
            fd[3 * per..4 * per].iter().all(|&d| (d - 0.022).abs() < 1e-4),
            "foot on the floor"
        );
        // A foot 0.2 m short of the edge: its whole grid (±0.08 m) is still on the floor.
        assert!(fd[..per].iter().all(|&d| (d - 0.022).abs() < 1e-4));
    }
}

#[test]
fn noise_and_blind_change_the_image_as_specified_and_stay_finite() {
    let cfg = DepthConfig::default();
    let (h, w) = (24, 32);
    let clean: Vec<f32> = (0..h * w).map(|k| 0.05 + 1.95 * (k as f32 / (h * w) as f32)).collect();
    let mut rng = StdRng::seed_from_u64(3);
    let mut diffs = Vec::new();
    for _ in 0..200 {
        let mut img = clean.clone();
        apply_noise(&mut img, h, w, &cfg, &mut rng);
        assert!(img.iter().all(|x| x.is_finite() && (0.0..=cfg.far).contains(x)));
        diffs.extend(img.iter().zip(&clean).map(|(a, b)| a - b).enumerate());
    }
    // What the scene puts too near for stereo reads 0 (unless an occlusion block covers
    // it, so here without blocks); an occluder that near reads 0 too.
    for cfg in [
        DepthConfig { block_prob: 0.0, ..cfg.clone() },
        DepthConfig { block_prob: 1.0, far: cfg.near * 1.5, ..cfg.clone() },
    ] {
        for _ in 0..50 {
            let mut img = clean.clone();
            apply_noise(&mut img, h, w, &cfg, &mut rng);
            for (&a, &b) in img.iter().zip(&clean) {
                assert!(
                    b >= cfg.near || a == 0.0 || (cfg.block_prob > 0.0 && a >= cfg.near),
                    "too near for stereo is invalid: {b} read as {a}"
                );
            }
        }
    }
    // Depth-dependent noise: far pixels scatter more than near ones (blocks and dropouts
    // aside, which the median absolute error ignores).
    let mad = |lo: usize, hi: usize| {
        let mut v: Vec<f32> =
            diffs.iter().filter(|(k, _)| (lo..hi).contains(k)).map(|(_, d)| d.abs()).collect();
        v.sort_by(f32::total_cmp);
        v[v.len() / 2]
    };
    let (near, far) = (mad(100, 200), mad(h * w - 150, h * w - 50));
    assert!(far > 2.0 * near, "noise grows with depth: near {near}, far {far}");
    // Blocks and dropouts show up over many frames.
    let zeros =
        diffs.iter().filter(|(k, d)| clean[*k] > cfg.near && (clean[*k] + d) == 0.0).count();
    assert!(zeros > 0, "dropouts happen");
    let mut img = clean.clone();
    blind(&mut img, &cfg, &mut rng);
    assert!(img.iter().all(|&x| x.is_finite() && (0.0..=cfg.blind_max).contains(&x)));
    let mean = img.iter().sum::<f32>() / img.len() as f32;
    assert!(mean < cfg.blind_max, "blind reads near objects everywhere");
    // Off: the clean image passes through.
    let quiet = DepthConfig {
        near: 0.0,
        near_std: 0.0,
        far_std: 0.0,
        block_prob: 0.0,
        dropout_prob: 0.0,
        ..cfg
    };
    let mut img = clean.clone();
    apply_noise(&mut img, h, w, &quiet, &mut rng);
    assert_eq!(img, clean);
}

#[test]
fn frames_arrive_after_the_latency() {
    let w = TerrainRays::new([], 0.0);
    let qp = RayScene::Terrain(&w);
    let cfg = DepthConfig { noise: false, ..Default::default() };
    let mut rig = CameraRig::nominal(&cfg);
    let mut rng = StdRng::seed_from_u64(1);
    let base = Pose::from_translation(Vector::new(0.0, 0.0, 0.3));
    rig.capture(&qp, base, 0.0, 1, &cfg, &mut rng);
    assert_eq!(rig.deliver(0.0, 0.1).0, 1, "at the start the first frame is all there is");
    rig.capture(&qp, base, 0.1, 2, &cfg, &mut rng);
    assert_eq!(rig.deliver(0.12, 0.1).0, 1, "frame 2 is still in flight");
    assert_eq!(rig.deliver(0.2, 0.1).0, 2);
    let img = rig.deliver(0.2, 0.1).1;
    assert!(img.iter().all(|x| x.is_finite()));
}
