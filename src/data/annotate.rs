//! Draw a frame's ground truth onto a (downscaled) copy: one coloured box per object with
//! "CLASS: INTERACTION" above it and the caption in a band below. For documentation samples
//! and visual checks; a built-in 5×7 font keeps it free of font files.

use super::endovis::Annotation;
use crate::labels;
use image::imageops::{resize, FilterType};
use image::{Rgb, RgbImage};

/// Distinct box colours per node class (tissue white).
const COLOURS: [[u8; 3]; 11] = [
    [255, 255, 255],
    [255, 210, 0],
    [0, 200, 255],
    [120, 255, 80],
    [255, 90, 200],
    [255, 140, 40],
    [80, 120, 255],
    [200, 120, 255],
    [0, 255, 190],
    [255, 60, 60],
    [190, 255, 0],
];

/// Copy of `img` scaled to `out_width`, with boxes, labels and (optionally) the caption drawn.
pub fn draw_annotations(
    img: &RgbImage,
    objects: &[Annotation],
    caption: Option<&str>,
    out_width: u32,
) -> RgbImage {
    let k = out_width as f32 / img.width() as f32;
    let out_h = (img.height() as f32 * k).round().max(1.0) as u32;
    let small = resize(img, out_width, out_h, FilterType::Triangle);
    let font_scale = if out_width >= 360 { 2 } else { 1 };
    let line_h = 9 * font_scale;
    let chars_per_line = (out_width as usize).saturating_sub(8) / (6 * font_scale as usize);
    let lines = caption
        .map(|c| wrap(&c.to_ascii_uppercase(), chars_per_line.max(1)))
        .unwrap_or_default();
    let band = if lines.is_empty() {
        0
    } else {
        lines.len() as u32 * line_h + 8
    };
    let mut out = RgbImage::from_pixel(out_width, out_h + band, Rgb([0, 0, 0]));
    image::imageops::replace(&mut out, &small, 0, 0);
    for o in objects {
        let c = Rgb(COLOURS[o.class.min(COLOURS.len() - 1)]);
        let b = o.bbox.map(|v| (v as f32 * k).round() as i64);
        rect(&mut out, b, c, out_h);
        if !o.is_tissue() {
            let label = format!(
                "{}: {}",
                labels::NODE_CLASSES[o.class],
                labels::INTERACTIONS[o.interaction]
            )
            .to_ascii_uppercase();
            // Labels too wide for the image drop to the small font.
            let fs = if label.len() as u32 * 6 * font_scale > out_width {
                1
            } else {
                font_scale
            };
            let lh = 9 * fs as i64;
            let ty = if b[1] >= lh + 2 { b[1] - lh } else { b[1] + 3 };
            let tx = b[0].clamp(
                0,
                (out_width as i64 - (label.len() as i64) * 6 * fs as i64).max(0),
            );
            text(&mut out, &label, tx, ty, fs, c, out_h);
        }
    }
    for (i, l) in lines.iter().enumerate() {
        text(
            &mut out,
            l,
            4,
            (out_h + 4 + i as u32 * line_h) as i64,
            font_scale,
            Rgb([255, 255, 255]),
            out_h + band,
        );
    }
    out
}

fn wrap(s: &str, n: usize) -> Vec<String> {
    let mut lines = vec![String::new()];
    for word in s.split(' ') {
        let cur = lines.last_mut().expect("one line");
        if !cur.is_empty() && cur.len() + 1 + word.len() > n {
            lines.push(word.to_string());
        } else {
            if !cur.is_empty() {
                cur.push(' ');
            }
            cur.push_str(word);
        }
    }
    lines
}

fn put(img: &mut RgbImage, x: i64, y: i64, c: Rgb<u8>, max_y: u32) {
    if x >= 0 && y >= 0 && (x as u32) < img.width() && (y as u32) < max_y.min(img.height()) {
        img.put_pixel(x as u32, y as u32, c);
    }
}

fn rect(img: &mut RgbImage, b: [i64; 4], c: Rgb<u8>, max_y: u32) {
    for t in 0..2 {
        for x in b[0]..=b[2] {
            put(img, x, b[1] + t, c, max_y);
            put(img, x, b[3] - t, c, max_y);
        }
        for y in b[1]..=b[3] {
            put(img, b[0] + t, y, c, max_y);
            put(img, b[2] - t, y, c, max_y);
        }
    }
}

fn text(img: &mut RgbImage, s: &str, x: i64, y: i64, scale: u32, c: Rgb<u8>, max_y: u32) {
    let sc = scale as i64;
    for (i, ch) in s.chars().enumerate() {
        let g = glyph(ch);
        let gx = x + i as i64 * 6 * sc;
        // Dark backing so labels stay readable on bright tissue.
        for yy in -1..8 * sc {
            for xx in -1..6 * sc {
                let p = (gx + xx, y + yy);
                if p.0 >= 0
                    && p.1 >= 0
                    && (p.0 as u32) < img.width()
                    && (p.1 as u32) < max_y.min(img.height())
                {
                    let q = img.get_pixel_mut(p.0 as u32, p.1 as u32);
                    *q = Rgb([q[0] / 3, q[1] / 3, q[2] / 3]);
                }
            }
        }
        for (row, bits) in g.iter().enumerate() {
            for col in 0..5 {
                if bits & (0x10 >> col) != 0 {
                    for dy in 0..sc {
                        for dx in 0..sc {
                            put(
                                img,
                                gx + col as i64 * sc + dx,
                                y + row as i64 * sc + dy,
                                c,
                                max_y,
                            );
                        }
                    }
                }
            }
        }
    }
}

/// 5×7 glyphs, one byte per row (low 5 bits, MSB left). Unknown characters draw blank.
fn glyph(c: char) -> [u8; 7] {
    match c {
        'A' => [14, 17, 17, 31, 17, 17, 17],
        'B' => [30, 17, 17, 30, 17, 17, 30],
        'C' => [14, 17, 16, 16, 16, 17, 14],
        'D' => [30, 17, 17, 17, 17, 17, 30],
        'E' => [31, 16, 16, 30, 16, 16, 31],
        'F' => [31, 16, 16, 30, 16, 16, 16],
        'G' => [14, 17, 16, 23, 17, 17, 15],
        'H' => [17, 17, 17, 31, 17, 17, 17],
        'I' => [14, 4, 4, 4, 4, 4, 14],
        'J' => [7, 2, 2, 2, 2, 18, 12],
        'K' => [17, 18, 20, 24, 20, 18, 17],
        'L' => [16, 16, 16, 16, 16, 16, 31],
        'M' => [17, 27, 21, 21, 17, 17, 17],
        'N' => [17, 17, 25, 21, 19, 17, 17],
        'O' => [14, 17, 17, 17, 17, 17, 14],
        'P' => [30, 17, 17, 30, 16, 16, 16],
        'Q' => [14, 17, 17, 17, 21, 18, 13],
        'R' => [30, 17, 17, 30, 20, 18, 17],
        'S' => [15, 16, 16, 14, 1, 1, 30],
        'T' => [31, 4, 4, 4, 4, 4, 4],
        'U' => [17, 17, 17, 17, 17, 17, 14],
        'V' => [17, 17, 17, 17, 17, 10, 4],
        'W' => [17, 17, 17, 21, 21, 21, 10],
        'X' => [17, 17, 10, 4, 10, 17, 17],
        'Y' => [17, 17, 17, 10, 4, 4, 4],
        'Z' => [31, 1, 2, 4, 8, 16, 31],
        '0' => [14, 17, 19, 21, 25, 17, 14],
        '1' => [4, 12, 4, 4, 4, 4, 14],
        '2' => [14, 17, 1, 2, 4, 8, 31],
        '3' => [31, 2, 4, 2, 1, 17, 14],
        '4' => [2, 6, 10, 18, 31, 2, 2],
        '5' => [31, 16, 30, 1, 1, 17, 14],
        '6' => [6, 8, 16, 30, 17, 17, 14],
        '7' => [31, 1, 2, 4, 8, 8, 8],
        '8' => [14, 17, 17, 14, 17, 17, 14],
        '9' => [14, 17, 17, 15, 1, 2, 12],
        '_' => [0, 0, 0, 0, 0, 0, 31],
        ':' => [0, 12, 12, 0, 12, 12, 0],
        '-' => [0, 0, 0, 31, 0, 0, 0],
        '.' => [0, 0, 0, 0, 0, 12, 12],
        ',' => [0, 0, 0, 0, 12, 4, 8],
        _ => [0; 7],
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn boxes_are_drawn_in_class_colour_at_scaled_position() {
        let img = RgbImage::from_pixel(200, 100, Rgb([10, 10, 10]));
        let objs = [Annotation {
            class: 3,
            bbox: [20, 40, 120, 90],
            interaction: 9,
        }];
        let out = draw_annotations(
            &img,
            &objs,
            Some("large needle driver is suturing tissue"),
            100,
        );
        assert_eq!(out.width(), 100);
        assert!(out.height() > 50, "caption band added");
        // Box corner (20,40)/2 = (10,20) has the class colour; the centre is untouched.
        assert_eq!(out.get_pixel(10, 20).0, COLOURS[3]);
        assert_eq!(out.get_pixel(35, 35).0, [10, 10, 10]);
    }
}
