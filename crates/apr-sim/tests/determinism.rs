//! The same seed gives byte-identical files, for any number of threads; another seed does not.

mod common;

use apr_sim::{Simulation, output::write_kitti_sequence};

fn write(seed: u64, threads: usize) -> Vec<(String, Vec<u8>)> {
    let dir = tempfile::tempdir().unwrap();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        let sim = Simulation::new(&common::light_config(), seed, 4).unwrap();
        write_kitti_sequence(dir.path(), 3, &sim, |_| {}).unwrap();
    });
    common::tree_bytes(dir.path())
}

#[test]
fn same_seed_same_bytes_on_one_and_two_threads() {
    let one = write(11, 1);
    let two = write(11, 2);
    let again = write(11, 2);
    let names: Vec<&str> = one.iter().map(|(n, _)| n.as_str()).collect();
    assert!(
        names.contains(&"sequences/03/velodyne/000003.bin"),
        "{names:?}"
    );
    assert!(
        names.contains(&"sequences/03/labels/000000.label"),
        "{names:?}"
    );
    assert!(names.contains(&"poses/03.txt"), "{names:?}");
    assert_eq!(one.len(), two.len());
    for ((na, a), (nb, b)) in one.iter().zip(&two) {
        assert_eq!(na, nb);
        assert!(a == b, "{na} differs between 1 and 2 threads");
    }
    assert_eq!(two, again);
    let other = write(12, 2);
    let bin = |t: &[(String, Vec<u8>)]| {
        t.iter()
            .find(|(n, _)| n.ends_with("000001.bin"))
            .unwrap()
            .1
            .clone()
    };
    assert_ne!(
        bin(&one),
        bin(&other),
        "another seed must give another scan"
    );
}
