//! Polygon geometry in normalized coordinates and the pixel-centre scanline rasteriser.

/// A point `[x, y]` in normalized coordinates.
pub(crate) type Pt = [f32; 2];

/// The x coordinate where edge `a -> b` crosses the horizontal line at `y`, using the half-open
/// rule (an edge counts when exactly one endpoint is at or below `y`). The same expression is used
/// by the rasteriser and by [`point_in_polygon`], so both agree bit for bit.
#[inline]
fn crossing_x(a: Pt, b: Pt, y: f32) -> Option<f32> {
    if (a[1] <= y) != (b[1] <= y) {
        Some(a[0] + (y - a[1]) * (b[0] - a[0]) / (b[1] - a[1]))
    } else {
        None
    }
}

/// Whether point `p` is inside the closed ring `polygon` (even-odd rule, half-open crossings:
/// the same test the rasteriser applies to pixel centres).
pub fn point_in_polygon(polygon: &[[f32; 2]], p: [f32; 2]) -> bool {
    let n = polygon.len();
    if n < 3 {
        return false;
    }
    let mut inside = false;
    for i in 0..n {
        if let Some(x) = crossing_x(polygon[i], polygon[(i + 1) % n], p[1]) {
            if x > p[0] {
                inside = !inside;
            }
        }
    }
    inside
}

#[inline]
fn centre(i: usize, size: f32) -> f32 {
    (i as f32 + 0.5) / size
}

/// Smallest pixel index `i` in `0..=w` whose centre is at or right of `x` (`w` when none).
fn first_at_or_after(x: f32, w: usize) -> usize {
    let wf = w as f32;
    // `as usize` saturates and maps NaN to 0; the loops below fix any rounding.
    let mut i = (x * wf - 0.5).ceil().clamp(0.0, wf) as usize;
    while i > 0 && centre(i - 1, wf) >= x {
        i -= 1;
    }
    while i < w && centre(i, wf) < x {
        i += 1;
    }
    i
}

/// Calls `f(row, x0, x1)` for every horizontal run `x0..x1` of pixels of a `w x h` grid whose
/// centres are inside `polygon`. Runs of one row are disjoint and increasing.
pub(crate) fn for_each_span(
    polygon: &[Pt],
    w: usize,
    h: usize,
    mut f: impl FnMut(usize, usize, usize),
) {
    spans_until(polygon, w, h, |j, a, b| {
        f(j, a, b);
        false
    });
}

/// Like [`for_each_span`], but stops as soon as `f` returns `true`; returns whether it stopped.
pub(crate) fn spans_until(
    polygon: &[Pt],
    w: usize,
    h: usize,
    mut f: impl FnMut(usize, usize, usize) -> bool,
) -> bool {
    let n = polygon.len();
    if n < 3 || w == 0 || h == 0 {
        return false;
    }
    let mut ymin = f32::INFINITY;
    let mut ymax = f32::NEG_INFINITY;
    for p in polygon {
        if p[1].is_finite() {
            ymin = ymin.min(p[1]);
            ymax = ymax.max(p[1]);
        }
    }
    if ymin > ymax {
        return false;
    }
    let hf = h as f32;
    let j0 = (ymin * hf - 1.0).floor().clamp(0.0, hf - 1.0) as usize;
    let j1 = (ymax * hf + 1.0).ceil().clamp(0.0, hf - 1.0) as usize;
    let mut xs: Vec<f32> = Vec::with_capacity(8);
    for j in j0..=j1 {
        let yc = centre(j, hf);
        xs.clear();
        for i in 0..n {
            if let Some(x) = crossing_x(polygon[i], polygon[(i + 1) % n], yc) {
                xs.push(x);
            }
        }
        if xs.len() < 2 {
            continue;
        }
        xs.sort_unstable_by(f32::total_cmp);
        for pair in xs.chunks_exact(2) {
            let a = first_at_or_after(pair[0], w);
            let b = first_at_or_after(pair[1], w);
            if b > a && f(j, a, b) {
                return true;
            }
        }
    }
    false
}

/// Rasterises a closed ring of normalized points into a `width x height` row-major 0/1 mask: a
/// pixel is 1 when its centre `((i + 0.5) / width, (j + 0.5) / height)` is inside the polygon
/// (exactly [`point_in_polygon`] applied to the centre).
pub fn rasterize_polygon(polygon: &[[f32; 2]], width: u32, height: u32) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let mut mask = vec![0u8; w * h];
    for_each_span(polygon, w, h, |j, a, b| mask[j * w + a..j * w + b].fill(1));
    mask
}

/// Area centroid of a ring (vertex mean for degenerate rings; `[0.5, 0.5]` for an empty one).
pub(crate) fn centroid(poly: &[Pt]) -> Pt {
    let n = poly.len();
    if n == 0 {
        return [0.5, 0.5];
    }
    let (mut a, mut cx, mut cy) = (0f64, 0f64, 0f64);
    for i in 0..n {
        let p = poly[i];
        let q = poly[(i + 1) % n];
        let cross = p[0] as f64 * q[1] as f64 - q[0] as f64 * p[1] as f64;
        a += cross;
        cx += (p[0] as f64 + q[0] as f64) * cross;
        cy += (p[1] as f64 + q[1] as f64) * cross;
    }
    if a.abs() < 1e-12 {
        let sx: f64 = poly.iter().map(|p| p[0] as f64).sum();
        let sy: f64 = poly.iter().map(|p| p[1] as f64).sum();
        return [(sx / n as f64) as f32, (sy / n as f64) as f32];
    }
    [(cx / (3.0 * a)) as f32, (cy / (3.0 * a)) as f32]
}

/// Absolute area of a ring (shoelace).
pub(crate) fn area(poly: &[Pt]) -> f32 {
    let n = poly.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0f64;
    for i in 0..n {
        let p = poly[i];
        let q = poly[(i + 1) % n];
        s += p[0] as f64 * q[1] as f64 - q[0] as f64 * p[1] as f64;
    }
    (s.abs() * 0.5) as f32
}

fn segment_distance(p: Pt, a: Pt, b: Pt) -> f32 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len2 = dx * dx + dy * dy;
    let t = if len2 > 0.0 {
        (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / len2).clamp(0.0, 1.0)
    } else {
        0.0
    };
    let (ex, ey) = (a[0] + t * dx - p[0], a[1] + t * dy - p[1]);
    (ex * ex + ey * ey).sqrt()
}

/// Distance from `p` to the region of `poly` (0 inside).
pub(crate) fn distance_to_polygon(poly: &[Pt], p: Pt) -> f32 {
    if point_in_polygon(poly, p) {
        return 0.0;
    }
    let n = poly.len();
    (0..n)
        .map(|i| segment_distance(p, poly[i], poly[(i + 1) % n]))
        .fold(f32::INFINITY, f32::min)
}

/// Sutherland–Hodgman clip of a ring to the unit square.
pub(crate) fn clip_to_unit(poly: &[Pt]) -> Vec<Pt> {
    let mut out: Vec<Pt> = poly.to_vec();
    for (axis, bound, keep_greater) in [
        (0, 0.0f32, true),
        (0, 1.0, false),
        (1, 0.0, true),
        (1, 1.0, false),
    ] {
        let input = std::mem::take(&mut out);
        let n = input.len();
        if n == 0 {
            break;
        }
        let inside = |p: &Pt| {
            if keep_greater {
                p[axis] >= bound
            } else {
                p[axis] <= bound
            }
        };
        let cut = |a: Pt, b: Pt| {
            let t = (bound - a[axis]) / (b[axis] - a[axis]);
            let mut p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            p[axis] = bound;
            p
        };
        for i in 0..n {
            let cur = input[i];
            let prev = input[(i + n - 1) % n];
            match (inside(&prev), inside(&cur)) {
                (true, true) => out.push(cur),
                (false, true) => {
                    out.push(cut(prev, cur));
                    out.push(cur);
                }
                (true, false) => out.push(cut(prev, cur)),
                (false, false) => {}
            }
        }
    }
    out.dedup_by(|a, b| a == b);
    while out.len() > 1 && out.first() == out.last() {
        out.pop();
    }
    if out.len() < 3 {
        out.clear();
    }
    out
}

/// Bounding box `[xmin, ymin, xmax, ymax]` of a ring.
pub(crate) fn bbox(poly: &[Pt]) -> [f32; 4] {
    let mut b = [
        f32::INFINITY,
        f32::INFINITY,
        f32::NEG_INFINITY,
        f32::NEG_INFINITY,
    ];
    for p in poly {
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    b
}

/// An oriented frame: centre, half extents along its local axes, rotation (local x along
/// `angle`; its sine and cosine are cached).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Frame {
    pub c: Pt,
    pub half: [f32; 2],
    sin: f32,
    cos: f32,
}

impl Frame {
    pub fn new(c: Pt, half: [f32; 2], angle: f32) -> Frame {
        let (sin, cos) = angle.sin_cos();
        Frame { c, half, sin, cos }
    }

    pub fn to_world(self, l: Pt) -> Pt {
        [
            self.c[0] + l[0] * self.cos - l[1] * self.sin,
            self.c[1] + l[0] * self.sin + l[1] * self.cos,
        ]
    }

    pub fn to_local(self, p: Pt) -> Pt {
        let (dx, dy) = (p[0] - self.c[0], p[1] - self.c[1]);
        [
            dx * self.cos + dy * self.sin,
            -dx * self.sin + dy * self.cos,
        ]
    }

    /// Rotates a direction into local axes.
    pub fn dir_to_local(&self, d: Pt) -> Pt {
        [
            d[0] * self.cos + d[1] * self.sin,
            -d[0] * self.sin + d[1] * self.cos,
        ]
    }

    /// The rectangle of this frame.
    pub fn rect(&self) -> Vec<Pt> {
        let [a, b] = self.half;
        [[a, b], [-a, b], [-a, -b], [a, -b]]
            .iter()
            .map(|&l| self.to_world(l))
            .collect()
    }

    /// The same frame with half extents grown by `m`.
    pub fn grown(&self, m: f32) -> Frame {
        Frame {
            half: [self.half[0] + m, self.half[1] + m],
            ..*self
        }
    }

    /// Distance of `p` (inside) to the rectangle's edge, in normalized units.
    pub fn edge_distance(&self, p: Pt) -> f32 {
        let l = self.to_local(p);
        (self.half[0] - l[0].abs()).min(self.half[1] - l[1].abs())
    }
}

/// A regular polygon approximating a disc.
pub(crate) fn disc(c: Pt, r: f32, n: usize) -> Vec<Pt> {
    (0..n)
        .map(|k| {
            let t = std::f32::consts::TAU * (k as f32 + 0.5) / n as f32;
            [c[0] + r * t.cos(), c[1] + r * t.sin()]
        })
        .collect()
}

/// A thick polyline as a polygon (mitred joins; the bends used by the generator are gentle).
pub(crate) fn thick_polyline(pts: &[Pt], half_width: f32) -> Vec<Pt> {
    let n = pts.len();
    if n < 2 {
        return Vec::new();
    }
    let normal = |a: Pt, b: Pt| {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let l = (dx * dx + dy * dy).sqrt().max(1e-9);
        [-dy / l, dx / l]
    };
    let mut left = Vec::with_capacity(n);
    let mut right = Vec::with_capacity(n);
    for i in 0..n {
        let m = if i == 0 {
            normal(pts[0], pts[1])
        } else if i == n - 1 {
            normal(pts[n - 2], pts[n - 1])
        } else {
            let a = normal(pts[i - 1], pts[i]);
            let b = normal(pts[i], pts[i + 1]);
            let s = [a[0] + b[0], a[1] + b[1]];
            let l = (s[0] * s[0] + s[1] * s[1]).sqrt().max(1e-9);
            let m = [s[0] / l, s[1] / l];
            let cos = (m[0] * a[0] + m[1] * a[1]).max(0.5);
            [m[0] / cos, m[1] / cos]
        };
        let p = pts[i];
        left.push([p[0] + m[0] * half_width, p[1] + m[1] * half_width]);
        right.push([p[0] - m[0] * half_width, p[1] - m[1] * half_width]);
    }
    right.reverse();
    left.extend(right);
    left
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rasteriser_equals_point_test() {
        let polys: Vec<Vec<Pt>> = vec![
            disc([0.4, 0.55], 0.23, 13),
            Frame::new([0.5, 0.5], [0.3, 0.1], 0.7).rect(),
            vec![[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]],
            vec![[0.1, 0.1], [0.9, 0.2], [0.2, 0.9], [0.8, 0.85]], // self-intersecting
            thick_polyline(&[[-0.1, 0.3], [0.4, 0.45], [1.1, 0.6]], 0.05),
        ];
        for poly in &polys {
            for (w, h) in [(7usize, 5usize), (64, 48), (33, 91)] {
                let m = rasterize_polygon(poly, w as u32, h as u32);
                for j in 0..h {
                    for i in 0..w {
                        let c = [(i as f32 + 0.5) / w as f32, (j as f32 + 0.5) / h as f32];
                        assert_eq!(
                            m[j * w + i] == 1,
                            point_in_polygon(poly, c),
                            "{i},{j} {w}x{h}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn clipping_and_area() {
        let sq = vec![[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]];
        let c = clip_to_unit(&sq);
        assert!((area(&c) - 0.25).abs() < 1e-6);
        assert!(c
            .iter()
            .all(|p| (0.0..=1.0).contains(&p[0]) && (0.0..=1.0).contains(&p[1])));
        let cen = centroid(&c);
        assert!((cen[0] - 0.25).abs() < 1e-5 && (cen[1] - 0.25).abs() < 1e-5);
        assert!(clip_to_unit(&[[2.0, 2.0], [3.0, 2.0], [3.0, 3.0]]).is_empty());
        assert!(
            rasterize_polygon(&[[f32::NAN, 0.0], [1.0, f32::NAN], [0.5, 0.5]], 8, 8).len() == 64
        );
    }
}
