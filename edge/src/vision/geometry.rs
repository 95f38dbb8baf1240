//! Boxes in image pixels (origin top-left, x right, y down) and the arithmetic the
//! trackers and the evaluation need: centres, intersection over union, clipping.

use opencv::core::Rect;
use seatrack_common::wire::BoxPx;

/// An axis-aligned box in image pixels; `x`/`y` is its top-left corner.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BBox {
    pub x: f32,
    pub y: f32,
    pub width: f32,
    pub height: f32,
}

impl BBox {
    pub fn new(x: f32, y: f32, width: f32, height: f32) -> Self {
        Self {
            x,
            y,
            width,
            height,
        }
    }

    /// A box of the given size centred on `(cx, cy)`.
    pub fn from_center(cx: f32, cy: f32, width: f32, height: f32) -> Self {
        Self {
            x: cx - width / 2.0,
            y: cy - height / 2.0,
            width,
            height,
        }
    }

    pub fn center(&self) -> (f32, f32) {
        (self.x + self.width / 2.0, self.y + self.height / 2.0)
    }

    pub fn area(&self) -> f32 {
        self.width.max(0.0) * self.height.max(0.0)
    }

    /// Whether every field is finite and the size positive.
    pub fn is_valid(&self) -> bool {
        [self.x, self.y, self.width, self.height]
            .iter()
            .all(|v| v.is_finite())
            && self.width > 0.0
            && self.height > 0.0
    }

    /// Area of the intersection; 0 for disjoint or invalid boxes.
    fn intersection(&self, other: &BBox) -> f32 {
        if !self.is_valid() || !other.is_valid() {
            return 0.0;
        }
        let ix = (self.x + self.width).min(other.x + other.width) - self.x.max(other.x);
        let iy = (self.y + self.height).min(other.y + other.height) - self.y.max(other.y);
        if ix <= 0.0 || iy <= 0.0 {
            return 0.0;
        }
        ix * iy
    }

    /// Intersection over union; 0 for disjoint or invalid boxes.
    pub fn iou(&self, other: &BBox) -> f32 {
        let inter = self.intersection(other);
        if inter == 0.0 {
            return 0.0;
        }
        inter / (self.area() + other.area() - inter)
    }

    /// The share of this box's area that lies inside `other` (0..=1); 0 for disjoint
    /// or invalid boxes.
    pub fn inside_fraction(&self, other: &BBox) -> f32 {
        let inter = self.intersection(other);
        if inter == 0.0 {
            return 0.0;
        }
        inter / self.area()
    }

    /// Euclidean distance between the centres, in pixels.
    pub fn center_distance(&self, other: &BBox) -> f32 {
        let (ax, ay) = self.center();
        let (bx, by) = other.center();
        ((ax - bx).powi(2) + (ay - by).powi(2)).sqrt()
    }

    /// The part of the box inside a `width` x `height` image, if any.
    pub fn clip(&self, width: f32, height: f32) -> Option<BBox> {
        let x0 = self.x.max(0.0);
        let y0 = self.y.max(0.0);
        let x1 = (self.x + self.width).min(width);
        let y1 = (self.y + self.height).min(height);
        (x1 > x0 && y1 > y0).then(|| BBox::new(x0, y0, x1 - x0, y1 - y0))
    }

    /// The smallest integer rectangle covering the box, clipped to the image; `None`
    /// when nothing of it is inside.
    pub fn to_rect_clipped(&self, width: i32, height: i32) -> Option<Rect> {
        if !self.is_valid() {
            return None;
        }
        let x0 = (self.x.floor() as i32).clamp(0, width);
        let y0 = (self.y.floor() as i32).clamp(0, height);
        let x1 = ((self.x + self.width).ceil() as i32).clamp(0, width);
        let y1 = ((self.y + self.height).ceil() as i32).clamp(0, height);
        (x1 > x0 && y1 > y0).then(|| Rect::new(x0, y0, x1 - x0, y1 - y0))
    }

    /// The same box grown by `factor` about its centre.
    pub fn scaled(&self, factor: f32) -> BBox {
        let (cx, cy) = self.center();
        BBox::from_center(cx, cy, self.width * factor, self.height * factor)
    }
}

impl From<Rect> for BBox {
    fn from(r: Rect) -> Self {
        BBox::new(r.x as f32, r.y as f32, r.width as f32, r.height as f32)
    }
}

impl From<BBox> for BoxPx {
    fn from(b: BBox) -> Self {
        BoxPx {
            x: b.x,
            y: b.y,
            width: b.width,
            height: b.height,
        }
    }
}

impl From<BoxPx> for BBox {
    fn from(b: BoxPx) -> Self {
        BBox::new(b.x, b.y, b.width, b.height)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn iou_of_hand_computed_boxes() {
        let a = BBox::new(0.0, 0.0, 10.0, 10.0);
        let cases = [
            // intersection 50, union 150
            ("half overlap", BBox::new(5.0, 0.0, 10.0, 10.0), 1.0 / 3.0),
            ("same box", a, 1.0),
            // intersection 25, union 100
            ("inside", BBox::new(2.0, 2.0, 5.0, 5.0), 0.25),
            ("disjoint", BBox::new(20.0, 20.0, 5.0, 5.0), 0.0),
            ("far", BBox::new(100.0, 100.0, 1.0, 1.0), 0.0),
            ("touching edge", BBox::new(10.0, 0.0, 10.0, 10.0), 0.0),
            ("zero area", BBox::new(2.0, 2.0, 0.0, 0.0), 0.0),
            ("zero width", BBox::new(2.0, 2.0, 0.0, 5.0), 0.0),
            ("negative width", BBox::new(5.0, 0.0, -3.0, 10.0), 0.0),
            ("negative height", BBox::new(0.0, 5.0, 10.0, -3.0), 0.0),
            ("nan x", BBox::new(f32::NAN, 0.0, 5.0, 5.0), 0.0),
            ("nan width", BBox::new(0.0, 0.0, f32::NAN, 5.0), 0.0),
            (
                "infinite width",
                BBox::new(0.0, 0.0, f32::INFINITY, 5.0),
                0.0,
            ),
        ];
        for (name, b, expected) in cases {
            assert!((a.iou(&b) - expected).abs() < 1e-6, "{name}: {}", a.iou(&b));
            assert_eq!(
                a.iou(&b).to_bits(),
                b.iou(&a).to_bits(),
                "{name}: symmetric"
            );
        }
        assert_eq!(a.iou(&a), 1.0);
        let empty = BBox::new(0.0, 0.0, 0.0, 0.0);
        assert_eq!(empty.iou(&empty), 0.0);
    }

    #[test]
    fn the_share_of_a_box_inside_another() {
        let small = BBox::new(10.0, 10.0, 10.0, 20.0);
        let large = BBox::new(0.0, 0.0, 40.0, 40.0);
        assert_eq!(small.inside_fraction(&large), 1.0);
        assert_eq!(large.inside_fraction(&small), 200.0 / 1600.0);
        // half of it sticks out to the right
        let half = BBox::new(35.0, 10.0, 10.0, 20.0);
        assert_eq!(half.inside_fraction(&large), 0.5);
        assert_eq!(BBox::new(50.0, 50.0, 5.0, 5.0).inside_fraction(&large), 0.0);
        assert_eq!(BBox::new(5.0, 5.0, 0.0, 5.0).inside_fraction(&large), 0.0);
        assert_eq!(
            BBox::new(f32::NAN, 5.0, 5.0, 5.0).inside_fraction(&large),
            0.0
        );
        assert_eq!(small.inside_fraction(&BBox::new(0.0, 0.0, -4.0, 4.0)), 0.0);
    }

    #[test]
    fn clipping_to_the_image() {
        let b = BBox::new(-5.0, 470.0, 20.0, 20.0);
        assert_eq!(
            b.clip(640.0, 480.0),
            Some(BBox::new(0.0, 470.0, 15.0, 10.0))
        );
        assert_eq!(BBox::new(700.0, 0.0, 5.0, 5.0).clip(640.0, 480.0), None);
        assert_eq!(b.to_rect_clipped(640, 480), Some(Rect::new(0, 470, 15, 10)));
    }
}
