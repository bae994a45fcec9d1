use super::*;

fn rot_y(a: f64) -> [f64; 9] {
    [a.cos(), 0.0, a.sin(), 0.0, 1.0, 0.0, -a.sin(), 0.0, a.cos()]
}

const BASELINE_M: f64 = 0.12;

/// Named matrices of a plausible rig (640x480, f 500, baseline 0.12 m), as OpenCV writes them.
fn fields() -> Vec<(&'static str, usize, usize, Vec<f64>)> {
    let k = |f: f64, cx: f64| vec![f, 0.0, cx, 0.0, f, 238.0, 0.0, 0.0, 1.0];
    let p = |tx: f64| {
        vec![
            500.0, 0.0, 321.0, tx, 0.0, 500.0, 241.0, 0.0, 0.0, 0.0, 1.0, 0.0,
        ]
    };
    vec![
        ("M1", 3, 3, k(534.8, 342.2)),
        ("D1", 1, 5, vec![-0.27, 0.03, 0.001, -0.0002, 0.1]),
        ("M2", 3, 3, k(536.1, 326.3)),
        ("D2", 1, 5, vec![-0.28, 0.09, 0.0, 0.0, -0.05]),
        ("R", 3, 3, rot_y(0.02).to_vec()),
        ("T", 3, 1, vec![-BASELINE_M, 0.0, 0.0]),
        ("R1", 3, 3, rot_y(0.01).to_vec()),
        ("R2", 3, 3, rot_y(-0.01).to_vec()),
        ("P1", 3, 4, p(0.0)),
        ("P2", 3, 4, p(-500.0 * BASELINE_M)),
    ]
}

fn yaml(fields: &[(&str, usize, usize, Vec<f64>)], extra: &str) -> String {
    let mut s = "%YAML:1.0\n---\n".to_owned();
    for (name, r, c, data) in fields {
        let data: Vec<String> = data.iter().map(|v| format!("{v:e}")).collect();
        s += &format!(
            "{name}: !!opencv-matrix\n   rows: {r}\n   cols: {c}\n   dt: d\n   data: [ {} ]\n",
            data.join(", ")
        );
    }
    s + extra
}

fn xml(fields: &[(&str, usize, usize, Vec<f64>)]) -> String {
    let mut s = "<?xml version=\"1.0\"?>\n<opencv_storage>\n".to_owned();
    for (name, r, c, data) in fields {
        let data: Vec<String> = data.iter().map(|v| format!("{v:e}")).collect();
        s += &format!(
            "<{name} type_id=\"opencv-matrix\">\n  <rows>{r}</rows>\n  <cols>{c}</cols>\n  <dt>d</dt>\n  <data>\n    {}</data></{name}>\n",
            data.join(" ")
        );
    }
    s + "<image_width>640</image_width>\n<image_height>480</image_height>\n</opencv_storage>\n"
}

fn ros(fields: &[(&str, usize, usize, Vec<f64>)], side: usize, extra: &str) -> String {
    let get = |n: &str| fields.iter().find(|f| f.0 == n).unwrap().3.clone();
    let m = |name: &str, r: usize, c: usize, d: Vec<f64>| {
        let d: Vec<String> = d.iter().map(|v| format!("{v}")).collect();
        format!(
            "{name}:\n  rows: {r}\n  cols: {c}\n  data: [{}]\n",
            d.join(", ")
        )
    };
    let i = side + 1;
    format!(
        "image_width: 640\nimage_height: 480\ncamera_name: narrow_stereo/{}\n{}distortion_model: plumb_bob\n{}{}{}{extra}",
        ["left", "right"][side],
        m("camera_matrix", 3, 3, get(&format!("M{i}"))),
        m("distortion_coefficients", 1, 5, get(&format!("D{i}"))),
        m("rectification_matrix", 3, 3, get(&format!("R{i}"))),
        m("projection_matrix", 3, 4, get(&format!("P{i}"))),
    )
}

struct Dir(PathBuf);

impl Dir {
    fn new(name: &str) -> Self {
        let d = std::env::temp_dir().join(format!("scv-calib-{name}-{}", std::process::id()));
        std::fs::create_dir_all(&d).unwrap();
        Self(d)
    }

    fn write(&self, name: &str, text: &str) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap();
        p
    }
}

impl Drop for Dir {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.0);
    }
}

#[test]
fn opencv_yaml_xml_and_ros_pairs_read_as_the_same_rig() {
    let dir = Dir::new("same");
    let f = fields();
    let from_yaml = StereoCalibration::load_opencv(&dir.write("c.yml", &yaml(&f, ""))).unwrap();
    let from_xml = StereoCalibration::load_opencv(&dir.write("c.xml", &xml(&f))).unwrap();
    let from_ros = StereoCalibration::load_ros(
        &dir.write("left.yaml", &ros(&f, 0, "")),
        &dir.write("right.yaml", &ros(&f, 1, "")),
    )
    .unwrap();
    assert_eq!(from_yaml.image_size, None);
    assert_eq!(from_xml.image_size, Some((640, 480)));
    assert_eq!(from_ros.image_size, Some((640, 480)));
    for c in [&from_yaml, &from_xml, &from_ros] {
        assert_eq!(c.left, from_xml.left);
        assert_eq!(c.right, from_xml.right);
        let rig = c.rig();
        assert!((rig.baseline_m - BASELINE_M).abs() < 1e-12);
        assert_eq!(
            (rig.fx_px, rig.cx_px, rig.cy_px, rig.right_cx_px),
            (500.0, 321.0, 241.0, 321.0)
        );
        let [l, r] = c.maps(640, 480).unwrap();
        assert_eq!(l.size(), (640, 480));
        assert_ne!(l.map_x(), r.map_x());
    }
    // A Q written by stereoRectify for this rig is accepted.
    let q = "Q: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ 1., 0., 0., -321., 0., 1., 0., -241., 0., 0., 0., 500., 0., 0., 8.3333333333333339e+00, 0. ]\n";
    StereoCalibration::load_opencv(&dir.write("q.yml", &yaml(&f, q))).unwrap();
    let e = from_xml.maps(320, 240).unwrap_err().to_string();
    assert!(e.contains("640x480") && e.contains("320x240"), "{e}");
}

#[test]
fn a_stereo_calibrate_file_is_rectified_as_stereo_rectify_would() {
    let dir = Dir::new("mdrt");
    let mut f = fields();
    f.retain(|x| !["R1", "R2", "P1", "P2"].contains(&x.0));
    let path = dir.write(
        "mdrt.yml",
        &yaml(&f, "image_width: 640\nimage_height: 480\n"),
    );
    let c = StereoCalibration::load_opencv(&path).unwrap();
    let rig = c.rig();
    // The mean fy of the cameras, a baseline of |T|, shared rows, zero disparity at infinity.
    assert!((rig.fx_px - (534.8 + 536.1) / 2.0).abs() < 1e-9, "{rig:?}");
    assert!((rig.baseline_m - BASELINE_M).abs() < 1e-9, "{rig:?}");
    assert_eq!(rig.cx_px, rig.right_cx_px);
    assert_eq!(c.image_size, Some((640, 480)));
    c.maps(640, 480).unwrap();
}

/// Loads the OpenCV YAML made of `fields` with `edit` applied; the error's text.
fn opencv_error(
    edit: impl FnOnce(&mut Vec<(&'static str, usize, usize, Vec<f64>)>),
    extra: &str,
) -> String {
    let dir = Dir::new("bad");
    let mut f = fields();
    edit(&mut f);
    let path = dir.write("bad.yml", &yaml(&f, extra));
    let e = StereoCalibration::load_opencv(&path)
        .unwrap_err()
        .to_string();
    assert!(e.contains("bad.yml"), "the error names the file: {e}");
    e
}

fn set(f: &mut [(&'static str, usize, usize, Vec<f64>)], name: &str, i: usize, v: f64) {
    f.iter_mut().find(|x| x.0 == name).unwrap().3[i] = v;
}

#[test]
fn malformed_and_inconsistent_opencv_files_are_refused_by_field() {
    let cases: Vec<(String, &str)> = vec![
        (opencv_error(|f| set(f, "M1", 0, 0.0), ""), "M1"),
        (opencv_error(|f| set(f, "M1", 0, -5.0), ""), "positive"),
        (opencv_error(|f| set(f, "M2", 1, 0.3), ""), "skew"),
        (
            opencv_error(|f| set(f, "M1", 8, 2.0), ""),
            "not a camera matrix",
        ),
        (opencv_error(|f| f.retain(|x| x.0 != "R2"), ""), "no R2"),
        (
            opencv_error(|f| f.retain(|x| !x.0.starts_with('P')), ""),
            "cv2.stereoRectify",
        ),
        (opencv_error(|f| set(f, "R1", 0, 0.5), ""), "not a rotation"),
        (opencv_error(|f| set(f, "P2", 3, 0.0), ""), "baseline of 0"),
        (opencv_error(|f| set(f, "P2", 3, 60.0), ""), "swapped"),
        (opencv_error(|f| set(f, "P2", 6, 250.0), ""), "share rows"),
        (opencv_error(|f| set(f, "P2", 7, 3.0), ""), "vertical"),
        (
            opencv_error(|f| set(f, "T", 0, -0.5), ""),
            "different calibrations",
        ),
        (
            opencv_error(
                |f| {
                    for v in &mut f.iter_mut().find(|x| x.0 == "T").unwrap().3 {
                        *v = 0.0
                    }
                },
                "",
            ),
            "baseline of 0",
        ),
        (
            opencv_error(
                |f| f.iter_mut().find(|x| x.0 == "D1").unwrap().3.push(0.1),
                "",
            ),
            "declares 1x5 = 5 values but holds 6",
        ),
        (
            opencv_error(
                |f| {
                    let d = &mut f.iter_mut().find(|x| x.0 == "D1").unwrap();
                    d.2 = 6;
                    d.3.push(0.1);
                },
                "",
            ),
            "6 coefficients",
        ),
        (
            opencv_error(
                |f| {
                    let d = &mut f.iter_mut().find(|x| x.0 == "D1").unwrap();
                    d.2 = 12;
                    d.3.resize(12, 0.0);
                    d.3[9] = 0.01;
                },
                "",
            ),
            "thin-prism",
        ),
        (
            opencv_error(
                |f| {
                    let d = &mut f.iter_mut().find(|x| x.0 == "M1").unwrap();
                    d.2 = 2;
                    d.3.truncate(6);
                },
                "",
            ),
            "3x3",
        ),
        (
            opencv_error(
                |f| {
                    f.iter_mut()
                        .find(|x| x.0 == "M1")
                        .unwrap()
                        .3
                        .pop()
                        .map(drop)
                        .unwrap_or(())
                },
                "",
            ),
            "holds 8",
        ),
        (
            opencv_error(|_| {}, "distortion_model: kannala\n"),
            "kannala",
        ),
        (opencv_error(|_| {}, "image_width: 640\n"), "image_height"),
        // stereoCalibrate files (no R1 R2 P1 P2) need R, T and the image size, and a fisheye
        // rig's rectification is not stereoRectify's.
        (
            opencv_error(
                |f| f.retain(|x| !["R1", "R2", "P1", "P2"].contains(&x.0)),
                "",
            ),
            "image_width",
        ),
        (
            opencv_error(
                |f| f.retain(|x| !["R1", "R2", "P1", "P2", "T"].contains(&x.0)),
                "image_width: 640\nimage_height: 480\n",
            ),
            "extrinsics R and T",
        ),
        (
            opencv_error(
                |f| {
                    f.retain(|x| !["R1", "R2", "P1", "P2"].contains(&x.0));
                    set(f, "T", 0, 0.0);
                },
                "image_width: 640\nimage_height: 480\n",
            ),
            "T is zero",
        ),
        (
            opencv_error(
                |f| {
                    f.retain(|x| !["R1", "R2", "P1", "P2"].contains(&x.0));
                    for d in ["D1", "D2"] {
                        let e = f.iter_mut().find(|x| x.0 == d).unwrap();
                        (e.1, e.2, e.3) = (1, 4, vec![0.05, -0.01, 0.002, -0.0003]);
                    }
                },
                "image_width: 640\nimage_height: 480\ndistortion_model: equidistant\n",
            ),
            "cv2.fisheye.stereoRectify",
        ),
        (
            opencv_error(|_| {}, "image_size: [ 640.5, 480 ]\n"),
            "640.5",
        ),
        (
            opencv_error(
                |_| {},
                "Q: !!opencv-matrix\n   rows: 4\n   cols: 4\n   dt: d\n   data: [ 1, 0, 0, -300, 0, 1, 0, -241, 0, 0, 0, 500, 0, 0, 8.33333333, 0 ]\n",
            ),
            "Q[0][3]",
        ),
    ];
    for (e, want) in cases {
        assert!(e.contains(want), "expected {want:?} in: {e}");
    }
    let dir = Dir::new("syntax");
    let e = StereoCalibration::load_opencv(&dir.write("s.yml", "M1: [1, 2\n"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not valid YAML"), "{e}");
    let e = StereoCalibration::load_opencv(&dir.write("s.xml", "<opencv_storage><M1>"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("not valid OpenCV FileStorage XML"), "{e}");
    let e = StereoCalibration::load_opencv(&dir.0.join("absent.yml"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot read") && e.contains("absent.yml"), "{e}");
    let big = dir.write("big.yml", &" ".repeat(2 << 20));
    assert!(
        StereoCalibration::load_opencv(&big)
            .unwrap_err()
            .to_string()
            .contains("at most")
    );
    // A truncated file is refused, never half-read.
    let full = yaml(&fields(), "");
    for cut in [full.len() / 3, full.len() / 2, full.len() - 20] {
        let p = dir.write("cut.yml", &full[..cut]);
        assert!(StereoCalibration::load_opencv(&p).is_err(), "cut at {cut}");
    }
}

#[test]
fn ros_pairs_are_checked_across_both_files() {
    let dir = Dir::new("ros");
    let f = fields();
    let left = dir.write("left.yaml", &ros(&f, 0, ""));
    let right = dir.write("right.yaml", &ros(&f, 1, ""));
    // Swapped files: the left has Tx != 0.
    let e = StereoCalibration::load_ros(&right, &left)
        .unwrap_err()
        .to_string();
    assert!(e.contains("Tx must be 0"), "{e}");
    let other_size = dir.write(
        "r2.yaml",
        &ros(&f, 1, "").replace("image_width: 640", "image_width: 1280"),
    );
    let e = StereoCalibration::load_ros(&left, &other_size)
        .unwrap_err()
        .to_string();
    assert!(e.contains("1280x480") && e.contains("640x480"), "{e}");
    let fisheye = dir.write(
        "r3.yaml",
        &ros(&f, 1, "").replace("plumb_bob", "equidistant"),
    );
    let e = StereoCalibration::load_ros(&left, &fisheye)
        .unwrap_err()
        .to_string();
    assert!(e.contains("equidistant model has 4"), "{e}");
    let unknown = dir.write(
        "r4.yaml",
        &ros(&f, 1, "").replace("plumb_bob", "pinhole_radtan"),
    );
    let e = StereoCalibration::load_ros(&left, &unknown)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("distortion_model") && e.contains("pinhole_radtan"),
        "{e}"
    );
    let no_size = dir.write(
        "r5.yaml",
        &ros(&f, 1, "").replace("image_width: 640\nimage_height: 480\n", ""),
    );
    let e = StereoCalibration::load_ros(&left, &no_size)
        .unwrap_err()
        .to_string();
    assert!(e.contains("no image_width"), "{e}");
    let nan = dir.write("r6.yaml", &ros(&f, 1, "").replace("-0.05", ".nan"));
    let e = StereoCalibration::load_ros(&left, &nan)
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("distortion_coefficients") && e.contains("not finite"),
        "{e}"
    );
}
