//! The board geometry against tables computed from the authors' board code, and the pad
//! homography against direct pinhole projection on random poses.

use drivers::board::{Board, homography_4, pad_homography, project};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

#[test]
fn legacy_marker_layout_of_angled_6x2() {
    let m = Board::angled_6x2().markers();
    let tl: Vec<(u32, f64, f64)> = m.iter().map(|(id, c)| (*id, c[0][0], c[0][1])).collect();
    let want = [
        (0, 0.0046, 0.0754),
        (1, 0.0846, 0.0754),
        (2, 0.1646, 0.0754),
        (3, 0.0446, 0.0354),
        (4, 0.1246, 0.0354),
        (5, 0.2046, 0.0354),
    ];
    assert_eq!(tl.len(), 6);
    for (g, w) in tl.iter().zip(&want) {
        assert_eq!(g.0, w.0);
        assert!(
            close(g.1, w.1, 1e-12) && close(g.2, w.2, 1e-12),
            "{g:?} vs {w:?}"
        );
    }
    // corners run TL, TR, BR, BL with side `marker`
    let c = m[0].1;
    assert!(close(c[1][0] - c[0][0], 0.0308, 1e-12) && close(c[0][1] - c[3][1], 0.0308, 1e-12));
}

#[test]
fn sensel_corners_of_angled_6x2() {
    let c = Board::angled_6x2().sensel_corners();
    let want = [
        [0.235, 0.18473, 0.09387],
        [0.0, 0.18473, 0.09387],
        [0.0, 0.08927, -0.00159],
        [0.235, 0.08927, -0.00159],
    ];
    for (g, w) in c.iter().zip(&want) {
        for i in 0..3 {
            assert!(close(g[i], w[i], 1e-5), "{g:?} vs {w:?}");
        }
    }
}

#[test]
fn homography_maps_cells_where_the_pinhole_projects_them() {
    let k = [347.36, 0.0, 332.31, 0.0, 348.14, 244.31, 0.0, 0.0, 1.0];
    let mut seed = 12345u64;
    let mut uni = || {
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (seed >> 11) as f64 / (1u64 << 53) as f64
    };
    let mut tested = 0;
    for board in [
        Board::angled_6x2(),
        Board::angled_6x2_90(),
        Board::default_5x3(),
    ] {
        for _ in 0..50 {
            let rvec = [
                2.0 * uni() - 1.0,
                0.6 * (2.0 * uni() - 1.0),
                0.6 * (2.0 * uni() - 1.0),
            ];
            let tvec = [
                0.1 * (2.0 * uni() - 1.0),
                0.1 * (2.0 * uni() - 1.0),
                0.3 + 0.4 * uni(),
            ];
            let Some((h, corners)) = pad_homography(&k, &board, rvec, tvec) else {
                continue; // a corner behind the camera
            };
            let c3 = board.sensel_corners()[3];
            let p = project(&k, rvec, tvec, c3).unwrap();
            assert!(close(p.0, corners[3].0, 1e-9) && close(p.1, corners[3].1, 1e-9));
            for _ in 0..20 {
                let (col, row) = (185.0 * uni(), 105.0 * uni());
                let w = h[6] * col + h[7] * row + h[8];
                let (u, v) = (
                    (h[0] * col + h[1] * row + h[2]) / w,
                    (h[3] * col + h[4] * row + h[5]) / w,
                );
                let (pu, pv) = project(&k, rvec, tvec, board.sensel_point(col, row)).unwrap();
                assert!(
                    close(u, pu, 1e-6) && close(v, pv, 1e-6),
                    "({col},{row}): H gives ({u},{v}), pinhole ({pu},{pv})"
                );
            }
            tested += 1;
        }
    }
    assert!(tested > 100, "only {tested} poses in front of the camera");
    // degenerate input: three collinear points
    let line = [(0.0, 0.0), (1.0, 0.0), (2.0, 0.0), (0.0, 1.0)];
    assert!(homography_4(line, line).is_none());
}
