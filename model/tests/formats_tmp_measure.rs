use model::camera::{project, unproject, CameraModel};
use nalgebra::Point2;
#[test]
fn measure() {
    let cases: Vec<(CameraModel, Vec<f64>)> = vec![
        (CameraModel::Opencv, vec![1000.0, 998.0, 641.3, 478.9, -0.21, 0.05, 0.0012, -0.0007]),
        (CameraModel::FullOpencv, vec![1000.0, 1002.0, 641.3, 478.9, -0.25, 0.08, 0.001, -0.0009, -0.01, 0.02, 0.004, 0.0008]),
        (CameraModel::OpencvFisheye, vec![620.0, 618.0, 641.3, 478.9, 0.03, -0.01, 0.002, -0.0005]),
        (CameraModel::RadTanThinPrismFisheye, vec![620.0, 619.0, 641.3, 478.9, 0.03, -0.01, 0.002, -0.0004, 0.0001, -0.00002, 0.0008, -0.0006, 0.0005, -0.0002, -0.0004, 0.0001]),
    ];
    for (m, p) in cases {
        let mut worst: f64 = 0.0;
        let t = std::time::Instant::now();
        let mut n = 0;
        for i in 0..=64 { for j in 0..=48 {
            let px = Point2::new(1280.0 * i as f64 / 64.0, 960.0 * j as f64 / 48.0);
            let r = unproject(m, &p, &px).unwrap();
            let b = project(m, &p, &r).unwrap();
            worst = worst.max((b - px).norm()); n += 1;
        }}
        println!("{m}: worst {worst:e} px over {n} px, {:.2} us per unproject+project", t.elapsed().as_secs_f64() * 1e6 / n as f64);
    }
}
