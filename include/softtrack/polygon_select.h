// Selecting the points of an organized cloud whose pixel lies inside an image polygon: the
// thesis's 2D-to-3D projection of the active constraint. No ROS node code here, only messages.
#pragma once

#include <cstdint>
#include <string>
#include <vector>

#include <geometry_msgs/Point.h>
#include <opencv2/core.hpp>
#include <sensor_msgs/PointCloud2.h>

namespace softtrack
{

/// Why `cloud` is not an organized cloud with float32 x, y, z that selectInsidePolygon can read
/// (height <= 1 or width 0, a field missing or outside the point, big-endian data, steps or data
/// shorter than the points they describe), or "" if it is.
std::string checkOrganizedCloud(const sensor_msgs::PointCloud2& cloud);

/// Why an active constraint of an `image_width` x `image_height` image cannot select the points of
/// a `cloud_width` x `cloud_height` organized cloud of the same view: a zero size, or a different
/// aspect (more than 2 % apart: the cloud would be stretched, so it is not that image's cloud).
/// "" if it can.
std::string checkConstraintSize(uint32_t image_width, uint32_t image_height, uint32_t cloud_width,
                                uint32_t cloud_height);

/// Why `polygon` (image pixels) is not a usable constraint of an `image_width` x `image_height`
/// image: fewer than 3 vertices, a non-finite vertex, or one more than 10 image sizes away from
/// the image (no tracker output; it would overflow the rasterisation's fixed point). "" if usable.
std::string checkConstraintPolygon(const std::vector<cv::Point2f>& polygon, uint32_t image_width,
                                   uint32_t image_height);

/// Scales a polygon given in the pixels of an image of `image_width` x `image_height` to the
/// rows and columns of a `cloud_width` x `cloud_height` organized cloud (the same camera view).
std::vector<cv::Point2f> scalePolygon(const std::vector<cv::Point2f>& polygon, int image_width,
                                      int image_height, int cloud_width, int cloud_height);

/// The points of `cloud` (organized, with float32 x, y, z first) whose pixel lies inside
/// `polygon` (cloud pixels) and whose coordinates are finite. The result is unorganized
/// (height 1), has the cloud's fields, header and point layout, and shares no memory with it.
/// Throws std::invalid_argument for an unorganized cloud or one without float x/y/z.
sensor_msgs::PointCloud2 selectInsidePolygon(const sensor_msgs::PointCloud2& cloud,
                                             const std::vector<cv::Point2f>& polygon);

/// 3D positions of the polygon's vertices on the surface: for each vertex, the nearest finite
/// cloud point within `search_radius` pixels; vertices with none are skipped.
std::vector<geometry_msgs::Point> polygonOnSurface(const sensor_msgs::PointCloud2& cloud,
                                                   const std::vector<cv::Point2f>& polygon,
                                                   int search_radius = 6);

}  // namespace softtrack
