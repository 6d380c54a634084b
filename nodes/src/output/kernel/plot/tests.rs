use super::*;
use crate::output::kernel::raster::encode_png;

#[test]
fn nice_steps_follow_the_1_2_5_rule() {
    let cases = [
        (10.0, 5, 2.0),
        (1.0, 5, 0.2),
        (100.0, 10, 10.0),
        (7.0, 6, 1.0),
        (0.037, 6, 0.005),
        (3.0e6, 6, 5.0e5),
        (13.0, 6, 2.0),
        (27.0, 6, 5.0),
        (42.0, 6, 5.0),
        (45.0, 6, 10.0),
    ];
    for (span, target, want) in cases {
        let got = nice_step(span, target);
        assert!((got - want).abs() <= 1e-12 * want, "span {span}: step {got}, want {want}");
    }
    for k in -6..7 {
        for m in [1.0, 2.0, 5.0] {
            let s = nice_step(m * 10f64.powi(k) * 6.0, 6);
            let e = s / 10f64.powf(s.log10().floor());
            assert!([1.0, 2.0, 5.0].iter().any(|x| (e - x).abs() < 1e-9), "step {s} is not 1-2-5");
        }
    }
}

#[test]
fn ticks_on_known_ranges() {
    assert_eq!(nice_ticks(0.0, 10.0, 5), vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]);
    assert_eq!(nice_ticks(-1.0, 1.0, 4), vec![-1.0, -0.5, 0.0, 0.5, 1.0]);
    assert_eq!(nice_ticks(0.13, 0.87, 6), vec![0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8]);
    let t = nice_ticks(-0.3, 0.3, 6);
    assert!(t.contains(&0.0) && !t.iter().any(|v| v.to_bits() == (-0.0f64).to_bits()));
    assert!(nice_ticks(1.0, 1.0, 5).is_empty());
    assert!(nice_ticks(f64::NAN, 1.0, 5).is_empty());
    assert_eq!(format_tick(0.30000000000000004, 0.1), "0.3");
    assert_eq!(format_tick(-0.0, 0.5), "0.0");
    assert_eq!(format_tick(1500.0, 500.0), "1500");
    assert_eq!(format_tick(2.5e7, 5e6), "2.5e7");
    assert_eq!(format_tick(1.25e6, 5e4), "1.25e6");
    assert_eq!(format_tick(1.2e-4, 2e-5), "1.2e-4");
    assert_eq!(format_tick(0.0, 2e-5), "0");
}

#[test]
fn data_to_pixel_round_trip() {
    let series = vec![Series2d::line("a", vec![[-3.0, 10.0], [7.0, -2.0]])];
    let params = PlotParams { x_label: "x".into(), y_label: "y".into(), title: Some("T".into()), ..Default::default() };
    let a = layout2d(&series, &params).unwrap();
    for p in [[-3.0, 10.0], [0.0, 0.0], [7.0, -2.0], [1.234, 5.678]] {
        let q = a.to_data(a.to_pixel(p));
        assert!((q[0] - p[0]).abs() < 1e-12 && (q[1] - p[1]).abs() < 1e-12);
    }
    // Range corners land on the plot-area corners.
    let c = a.to_pixel([a.x_range.0, a.y_range.1]);
    assert!((c[0] - a.left).abs() < 1e-9 && (c[1] - a.top).abs() < 1e-9);
}

#[test]
fn plotted_line_lands_on_expected_pixels() {
    let color = [200, 0, 0];
    let mut s = Series2d::line("level", vec![[0.0, 0.25], [1.0, 0.25]]);
    s.color = Some(color);
    s.line_width = 3.0;
    let params = PlotParams {
        x_range: Some((0.0, 1.0)),
        y_range: Some((0.0, 1.0)),
        grid: false,
        legend: LegendPosition::None,
        ..Default::default()
    };
    let plot = plot2d(&[s], &params).unwrap();
    let a = plot.axes;
    let y = a.to_pixel([0.5, 0.25])[1].round() as i64;
    let (x0, x1) = (a.left as i64 + 3, a.right as i64 - 3);
    for x in x0..=x1 {
        assert_eq!(plot.image.get(x, y), Some(color), "pixel ({x}, {y}) not on the line");
        assert_eq!(plot.image.get(x, y - 4), Some([255, 255, 255]));
        assert_eq!(plot.image.get(x, y + 4), Some([255, 255, 255]));
    }
    // A diagonal: every pixel centre on the segment is coloured.
    let mut d = Series2d::line("diag", vec![[0.1, 0.1], [0.9, 0.9]]);
    d.color = Some([0, 0, 200]);
    let plot = plot2d(&[d], &params).unwrap();
    for i in 0..=20 {
        let t = 0.1 + 0.8 * i as f64 / 20.0;
        let q = plot.axes.to_pixel([t, t]);
        let c = plot.image.get(q[0].round() as i64, q[1].round() as i64).unwrap();
        assert!(c[2] > 150 && c[0] < 120, "diagonal pixel {q:?} is {c:?}");
    }
}

#[test]
fn legend_lists_every_named_series() {
    let names = ["subject A", "subject B", "subject C"];
    let mut series: Vec<Series2d> = names
        .iter()
        .enumerate()
        .map(|(i, n)| Series2d::line(n, (0..20).map(|k| [k as f64, (k as f64 * 0.3 + i as f64).sin()]).collect()))
        .collect();
    series.push(Series2d::scatter("", vec![[1.0, 0.0]]));
    let plot = plot2d(&series, &PlotParams::default()).unwrap();
    assert_eq!(plot.legend.len(), 3);
    for (k, e) in plot.legend.iter().enumerate() {
        assert_eq!(e.name, names[k]);
        assert_eq!(e.color, palette(k));
        let [x0, y0, x1, y1] = e.sample;
        let mut found = false;
        for y in y0..=y1 {
            for x in x0..=x1 {
                found |= plot.image.get(x, y) == Some(e.color);
            }
        }
        assert!(found, "legend sample of {} not drawn", e.name);
        // Text right of the sample.
        let dark = (y0..=y1)
            .flat_map(|y| (x1 + 4..x1 + 60).map(move |x| (x, y)))
            .filter(|&(x, y)| plot.image.get(x, y) == Some([0, 0, 0]))
            .count();
        assert!(dark > 10);
    }
    assert!(PALETTE.iter().enumerate().all(|(i, a)| PALETTE[i + 1..].iter().all(|b| a != b)));
}

#[test]
fn bar_chart_bars_have_the_right_heights() {
    let cats: Vec<String> = (1..=3).map(|j| format!("b{j}")).collect();
    let groups = vec![
        BarGroup { name: "s1".into(), values: vec![1.0, -0.5, 0.25], color: None },
        BarGroup { name: "s2".into(), values: vec![0.5, 0.75, -1.0], color: None },
    ];
    let params = PlotParams {
        y_range: Some((-1.2, 1.2)),
        grid: false,
        legend: LegendPosition::BottomLeft,
        ..Default::default()
    };
    let plot = bar_chart(&cats, &groups, &params).unwrap();
    let a = plot.axes;
    for (g, grp) in groups.iter().enumerate() {
        for (i, v) in grp.values.iter().enumerate() {
            let xc = i as f64 - 0.4 + (g as f64 + 0.5) * 0.4;
            let inside = a.to_pixel([xc, v * 0.9]);
            let outside = a.to_pixel([xc, v * 1.1]);
            assert_eq!(plot.image.get(inside[0].round() as i64, inside[1].round() as i64), Some(palette(g)));
            assert_ne!(plot.image.get(outside[0].round() as i64, outside[1].round() as i64), Some(palette(g)));
        }
    }
    assert!(bar_chart(&cats, &[BarGroup { name: "x".into(), values: vec![1.0], color: None }], &params).is_err());
}

#[test]
fn plot3d_projection_and_drawing() {
    // A helix: its projection under the default view matches the analytic basis.
    let pts: Vec<[f64; 3]> = (0..200)
        .map(|k| {
            let t = k as f64 * 0.05;
            [t.cos(), t.sin(), t * 0.1]
        })
        .collect();
    let mut s = Series3d::line("helix", pts.clone());
    s.color = Some([0, 150, 0]);
    let params = Plot3dParams {
        plot: PlotParams {
            x_label: "x0".into(),
            y_label: "x1".into(),
            title: Some("Fig. 6".into()),
            ..Default::default()
        },
        z_label: "x2".into(),
        ..Default::default()
    };
    let Plot3d { image: img, axes: ax, legend } = plot3d(&[s.clone()], &params).unwrap();
    assert_eq!(legend.len(), 1);
    // Cube centre maps to the image's horizontal centre; projection is linear.
    let mid = |a: [f64; 3], b: [f64; 3]| [0, 1, 2].map(|k| (a[k] + b[k]) / 2.0);
    let (pa, pb) = (pts[10], pts[150]);
    let m = ax.to_pixel(mid(pa, pb));
    let (qa, qb) = (ax.to_pixel(pa), ax.to_pixel(pb));
    assert!((m[0] - (qa[0] + qb[0]) / 2.0).abs() < 1e-9 && (m[1] - (qa[1] + qb[1]) / 2.0).abs() < 1e-9);
    // Looking from azimuth -60 (from +x, -y): the +z direction goes up on screen and
    // the viewer-facing corner is nearest.
    let lo = [ax.ranges[0].0, ax.ranges[1].0, ax.ranges[2].0];
    let hi_z = [lo[0], lo[1], ax.ranges[2].1];
    assert!(ax.to_pixel(hi_z)[1] < ax.to_pixel(lo)[1]);
    assert!(
        ax.depth([ax.ranges[0].1, ax.ranges[1].0, ax.ranges[2].1])
            > ax.depth([ax.ranges[0].0, ax.ranges[1].1, ax.ranges[2].0])
    );
    // The curve is drawn where it projects.
    let hits = pts
        .iter()
        .step_by(10)
        .filter(|p| {
            let q = ax.to_pixel(**p);
            img.get(q[0].round() as i64, q[1].round() as i64).is_some_and(|c| c[1] > 140 && c[0] < 80 && c[2] < 80)
        })
        .count();
    assert!(hits >= 18, "only {hits} of 20 curve samples drawn");
    // Everything stays inside the image, and the figure encodes as PNG.
    for p in &pts {
        let q = ax.to_pixel(*p);
        assert!(q[0] > 0.0 && q[1] > 0.0 && q[0] < 800.0 && q[1] < 600.0);
    }
    assert!(!encode_png(&img).unwrap().is_empty());
    let bad = Series3d::line("bad", vec![[0.0, f64::NAN, 0.0]]);
    assert!(plot3d(&[bad], &params).is_err());
}

#[test]
fn plots_are_deterministic_and_reject_bad_input() {
    let s = vec![Series2d::scatter("pts", (0..50).map(|k| [k as f64, (k * k) as f64]).collect())];
    let a = plot2d(&s, &PlotParams::default()).unwrap();
    let b = plot2d(&s, &PlotParams::default()).unwrap();
    assert_eq!(a, b);
    assert!(plot2d(&[Series2d::line("n", vec![[0.0, f64::INFINITY]])], &PlotParams::default()).is_err());
    assert!(plot2d(&[], &PlotParams::default()).is_err());
    assert!(plot2d(&s, &PlotParams { x_range: Some((1.0, 0.0)), ..Default::default() }).is_err());
    assert!(plot2d(&s, &PlotParams { width: 10, ..Default::default() }).is_err());
    // A constant series still gets a valid range.
    let c = vec![Series2d::line("c", vec![[0.0, 5.0], [1.0, 5.0]])];
    let ax = layout2d(&c, &PlotParams::default()).unwrap();
    assert!(ax.y_range.0 < 5.0 && ax.y_range.1 > 5.0);
}

mod props {
    use super::super::*;
    use proptest::prelude::*;

    proptest! {
        #![proptest_config(ProptestConfig { cases: 256, ..ProptestConfig::default() })]
        #[test]
        fn ticks_are_evenly_spaced_1_2_5_multiples_inside_the_range(lo in -1e6f64..1e6, span in 1e-6f64..1e6, target in 2usize..12) {
            let hi = lo + span;
            let t = nice_ticks(lo, hi, target);
            let step = nice_step(span, target);
            prop_assert!(!t.is_empty());
            // Between roughly target/2.5 and 2.5 target intervals.
            prop_assert!((t.len() as f64) <= 2.5 * target as f64 + 2.0);
            for v in &t {
                prop_assert!(*v >= lo - 1e-9 * step && *v <= hi + 1e-9 * step);
                let k = v / step;
                prop_assert!((k - k.round()).abs() < 1e-6);
            }
            for w in t.windows(2) {
                prop_assert!(((w[1] - w[0]) - step).abs() < 1e-6 * step);
            }
        }
    }
}
