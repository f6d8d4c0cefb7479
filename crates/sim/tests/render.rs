//! Cameras: where things appear, height shading, what the wrist cameras show.

mod common;

use common::*;
use seeq_sim::geom::*;
use seeq_sim::render::{base_pixel, shade, TABLE_RGB, TRAY_FLOOR_DIM};
use seeq_sim::world::RIGHT;
use seeq_sim::{Camera, Color, Layout, PlaceStep, Rgb8Image, TaskConfig, World};

fn single_block(xy: [f32; 2]) -> World {
    let layout = Layout {
        blocks: vec![(Color::Red, xy), (Color::Green, [-0.2, 0.25])],
        trays: vec![(Color::Blue, [0.2, 0.2]), (Color::Yellow, [-0.2, 0.05])],
        steps: vec![PlaceStep { block: 0, tray: 0 }, PlaceStep { block: 1, tray: 1 }],
    };
    World::from_layout(layout, &TaskConfig::default(), 1)
}

fn columns_with(img: &Rgb8Image, row: usize, rgb: [u8; 3]) -> Vec<usize> {
    (0..img.width).filter(|&c| img.pixel(c, row) == rgb).collect()
}

#[test]
fn camera_names_and_sizes() {
    let names: Vec<&str> = Camera::ALL.iter().map(|c| c.name()).collect();
    assert_eq!(names, ["base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb"]);
    assert_eq!(Camera::from_name("left_wrist_0_rgb"), Some(Camera::LeftWrist));
    let w = single_block([0.1, -0.05]);
    for cam in Camera::ALL {
        let img = w.render(cam);
        assert_eq!((img.width, img.height, img.data.len()), (32, 32, 32 * 32 * 3));
        let big = w.render_at(cam, 48);
        assert_eq!(big.data.len(), 48 * 48 * 3);
    }
}

#[test]
fn a_block_shows_at_its_pixel_in_the_base_camera() {
    for size in [32usize, 48] {
        for xy in [[0.1f32, -0.05], [-0.21, 0.13], [0.0, 0.0]] {
            let w = single_block(xy);
            let img = w.render_at(Camera::Base, size);
            // Orthographic top-down over the table: column from x (left to right), row from y (far side on top).
            let col = ((xy[0] + TABLE_HALF) / (2.0 * TABLE_HALF) * size as f32) as usize;
            let row = ((TABLE_HALF - xy[1]) / (2.0 * TABLE_HALF) * size as f32) as usize;
            assert_eq!(base_pixel(xy[0], xy[1], size), (col, row));
            let red = shade(Color::Red.rgb(), BLOCK_TABLE_Z + BLOCK_HALF);
            assert_eq!(img.pixel(col, row), red, "size {size} block at {xy:?}");
            // Its footprint, and nothing red well outside it.
            let span = (2.0 * BLOCK_HALF / (2.0 * TABLE_HALF) * size as f32).floor() as usize;
            let reds = columns_with(&img, row, red);
            assert!(reds.len() >= span && reds.len() <= span + 1, "{reds:?}");
            assert!(reds.iter().all(|&c| c.abs_diff(col) <= span));
            let (fc, fr) = base_pixel(xy[0] + 0.1, xy[1], size);
            assert_ne!(img.pixel(fc, fr), red);
        }
    }
}

#[test]
fn trays_show_their_colour_and_height_darkens() {
    let w = single_block([0.1, -0.05]);
    let img = w.render(Camera::Base);
    let (c, r) = base_pixel(0.2, 0.2, 32);
    let floor = shade(Color::Blue.rgb().map(|v| (v as f32 * TRAY_FLOOR_DIM).round() as u8), TRAY_FLOOR_Z);
    assert_eq!(img.pixel(c, r), floor);
    let (c, r) = base_pixel(0.0, -0.2, 32);
    assert_eq!(img.pixel(c, r), shade(TABLE_RGB, 0.0));
    // Lifting a block brightens it in the base view.
    let mut w = single_block([0.1, -0.05]);
    let b = w.blocks()[0].pos;
    drive(&mut w, RIGHT, [b[0], b[1], 0.1], 0.0, 100);
    drive(&mut w, RIGHT, b, 0.0, 100);
    drive(&mut w, RIGHT, b, 1.0, 20);
    let (c, r) = base_pixel(b[0], b[1], 32);
    let low = w.render(Camera::Base).pixel(c, r);
    drive(&mut w, RIGHT, [b[0], b[1], 0.2], 1.0, 100);
    // The fingers straddle the block; the pixel at its centre still shows the block.
    let high = w.render(Camera::Base).pixel(c, r);
    assert!(high.iter().zip(&low).all(|(h, l)| h >= l) && high != low, "{low:?} -> {high:?}");
    assert_eq!(high, shade(Color::Red.rgb(), 0.2 + BLOCK_HALF));
}

#[test]
fn the_wrist_camera_centres_on_the_ee() {
    let size = 32;
    let mut w = single_block([0.1, -0.05]);
    let b = w.blocks()[0].pos;
    let h = 0.08; // grasp point above the block centre
    drive(&mut w, RIGHT, [b[0], b[1], b[2] + h], 0.0, 100);
    let img = w.render_at(Camera::RightWrist, size);
    let red = shade(Color::Red.rgb(), b[2] + BLOCK_HALF);
    for (c, r) in [(15, 15), (16, 16), (15, 16), (16, 15)] {
        assert_eq!(img.pixel(c, r), red, "centre pixel {c},{r}");
    }
    // Symmetric about the centre column.
    let reds = columns_with(&img, 16, red);
    assert_eq!(reds.first().unwrap() + reds.last().unwrap(), size - 1, "{reds:?}");
    // Shift the EE 3 cm right: the block appears left of centre where the pinhole model puts it.
    let dx = 0.03;
    drive(&mut w, RIGHT, [b[0] + dx, b[1], b[2] + h], 0.0, 100);
    let img = w.render_at(Camera::RightWrist, size);
    let depth = b[2] + h + WRIST_CAM_UP - (b[2] + BLOCK_HALF);
    let px = |x_rel: f32| (x_rel / (depth * WRIST_TAN_HALF_FOV) + 1.0) * size as f32 / 2.0;
    let (left, right) = (px(-dx - BLOCK_HALF), px(-dx + BLOCK_HALF));
    let reds = columns_with(&img, 16, red);
    assert!(!reds.is_empty());
    let (first, last) = (*reds.first().unwrap() as f32, *reds.last().unwrap() as f32 + 1.0);
    assert!((first - left).abs() <= 1.0 && (last - right).abs() <= 1.0, "{reds:?} vs {left}..{right}");
    assert!(last < size as f32 / 2.0 + 2.0, "left of centre");
    // The other wrist camera does not see it.
    let other = w.render_at(Camera::LeftWrist, size);
    assert!(other.data.chunks(3).all(|p| p != red));
}

#[test]
fn the_wrist_camera_shows_the_gripper_and_a_held_block() {
    let mut w = single_block([0.1, -0.05]);
    let b = w.blocks()[0].pos;
    drive(&mut w, RIGHT, [b[0], b[1], 0.1], 0.0, 100);
    drive(&mut w, RIGHT, b, 0.0, 100);
    let open = w.render(Camera::RightWrist);
    drive(&mut w, RIGHT, b, 1.0, 20);
    assert!(w.arms()[RIGHT].held.is_some());
    let closed = w.render(Camera::RightWrist);
    assert_ne!(open, closed, "closing the fingers changes the wrist view");
    drive(&mut w, RIGHT, [b[0], b[1], 0.2], 1.0, 100);
    let lifted = w.render(Camera::RightWrist);
    // Held at the grasp point: it stays in the middle of the view, lit at its new height.
    assert_eq!(lifted.pixel(16, 16), shade(Color::Red.rgb(), 0.2 + BLOCK_HALF));
}

#[test]
fn the_wrist_camera_turns_with_yaw() {
    let mut w = single_block([0.1, -0.05]);
    let b = w.blocks()[0].pos;
    drive(&mut w, RIGHT, [b[0] + 0.03, b[1], b[2] + 0.08], 0.0, 100);
    let straight = w.render(Camera::RightWrist);
    let mut a = w.state();
    a[7 + 5] = std::f32::consts::FRAC_PI_2;
    for _ in 0..20 {
        w.step(&a);
    }
    let turned = w.render(Camera::RightWrist);
    let red = shade(Color::Red.rgb(), b[2] + BLOCK_HALF);
    // The block is at -x of the EE: left of centre at yaw 0. Turned +90 degrees, image up points along
    // world -x, so the block moves to the top of the centre column.
    let in_row = |img: &Rgb8Image, cols: std::ops::Range<usize>| cols.filter(|&c| img.pixel(c, 16) == red).count();
    let in_col = |img: &Rgb8Image, rows: std::ops::Range<usize>| rows.filter(|&r| img.pixel(16, r) == red).count();
    assert!(in_row(&straight, 0..16) > 0 && in_row(&straight, 16..32) == 0 && in_col(&straight, 0..32) == 0);
    assert!(in_col(&turned, 0..16) > 0 && in_col(&turned, 16..32) == 0 && in_row(&turned, 0..16) == 0);
}
