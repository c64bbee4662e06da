// Selecting the points of an organized cloud whose pixel lies inside an image polygon: the
// thesis's 2D-to-3D projection of the active constraint. No ROS node code here, only messages.
#pragma once

#include <vector>

#include <geometry_msgs/Point.h>
#include <opencv2/core.hpp>
#include <sensor_msgs/PointCloud2.h>

namespace softtrack
{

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
