//! Cross-checks Gallop's own `configs/robots/lite3.urdf` against the vendor reference URDF
//! (deep_robotics_model) kept in `../shared/reference`: total mass, every joint's origin,
//! axis and limits. Where the reference is not on this machine the check says so and
//! falls back to the numbers of FACTS.md written out here.
use gallop_sim::robot::RobotModel;
use std::path::Path;

fn reference() -> Option<RobotModel> {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../shared/reference/lite3/deep_robotics_model/Lite3.urdf");
    let text = std::fs::read_to_string(&p).ok()?;
    // The reference has visual meshes; our parser reads inertials, joints and the collision
    // primitives, which is what is compared.
    Some(RobotModel::from_urdf(&text).expect("reference parses"))
}

#[test]
fn own_urdf_matches_the_reference() {
    let ours = RobotModel::lite3();
    assert_eq!(ours.links.len(), 17);
    assert_eq!(ours.joints.iter().filter(|j| j.axis.is_some()).count(), 12);
    let Some(theirs) = reference() else {
        eprintln!("reference URDF not found; checking FACTS.md numbers only");
        assert!((ours.total_mass() - 11.9376).abs() < 1e-3);
        return;
    };
    assert!(
        (ours.total_mass() - theirs.total_mass()).abs() < 1e-4,
        "mass {} vs {}",
        ours.total_mass(),
        theirs.total_mass()
    );
    for j in &theirs.joints {
        let o = ours
            .joints
            .iter()
            .find(|k| k.name == j.name)
            .unwrap_or_else(|| panic!("joint {} missing", j.name));
        assert!(
            (o.origin - j.origin).length() < 1e-6,
            "{}: origin {:?} vs {:?}",
            j.name,
            o.origin,
            j.origin
        );
        assert_eq!(o.axis.is_some(), j.axis.is_some(), "{}", j.name);
        if let (Some(a), Some(b)) = (o.axis, j.axis) {
            assert!((a - b).length() < 1e-6, "{}: axis", j.name);
            assert!(
                (o.lower - j.lower).abs() < 1e-6 && (o.upper - j.upper).abs() < 1e-6,
                "{}: limits",
                j.name
            );
            assert!(
                (o.effort - j.effort).abs() < 1e-6 && (o.velocity - j.velocity).abs() < 1e-6,
                "{}: effort/velocity",
                j.name
            );
        }
        assert_eq!(ours.links[o.parent].name, theirs.links[j.parent].name);
        assert_eq!(ours.links[o.child].name, theirs.links[j.child].name);
    }
    for l in &theirs.links {
        let o = ours.links.iter().find(|k| k.name == l.name).unwrap();
        assert!((o.mass - l.mass).abs() < 1e-6, "{}: mass", l.name);
        assert!((o.com - l.com).length() < 1e-6, "{}: com {:?} vs {:?}", l.name, o.com, l.com);
        assert!((o.inertia - l.inertia).length() < 1e-8, "{}: inertia", l.name);
    }
}
